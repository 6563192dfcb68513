cmake_minimum_required(VERSION 3.25)
project(wmvs LANGUAGES C CXX VERSION 0.1.0)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(WMVS_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(WMVS_BUILD_TESTS "Build the GoogleTest suite" ON)
option(WMVS_BUILD_BENCHMARKS "Build the benchmark executables" ON)
option(WMVS_NATIVE "Compile for the host CPU (-march=native)" ON)

add_compile_options(-Wall -Wextra)
set(CMAKE_CXX_FLAGS_RELEASE "-O3 -DNDEBUG")
set(CMAKE_CXX_FLAGS_RELWITHDEBINFO "-O2 -g")
if(WMVS_NATIVE)
  add_compile_options(-march=native)
endif()
if(WMVS_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(OpenMP REQUIRED)
find_package(nlohmann_json 3 REQUIRED)

# Sources include each other as "core/tensor.h", "nn/linear.h", ...
include_directories(${CMAKE_CURRENT_SOURCE_DIR})

add_subdirectory(core)
add_subdirectory(nn)
add_subdirectory(deploy)
add_subdirectory(data)
add_subdirectory(train)

if(WMVS_BUILD_TESTS OR WMVS_BUILD_BENCHMARKS)
  enable_testing()
  add_subdirectory(tests)
endif()
