# Robot and camera interfaces, RM75 kinematics, the simulated rig, drivers, and the runtime.
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs calib3d video videoio aruco)
# ViSP 3.5 (Debian libvisp-dev) for the geometric baselines in deploy/baselines/: image moments and their
# interaction matrices (core, visual_features), the control law (vs) and their own AprilTag detector
# (detection). Its headers live in /usr/include/x86_64-linux-gnu, a compiler system directory, so they add no
# -Wall -Wextra warnings. VISPConfig.cmake overwrites CMAKE_CXX_STANDARD (with its own 17) and appends to
# CMAKE_CXX_FLAGS in the calling scope, so both are restored after it: the project stays C++20.
set(WMVS_SAVED_CXX_STANDARD ${CMAKE_CXX_STANDARD})
set(WMVS_SAVED_CXX_FLAGS "${CMAKE_CXX_FLAGS}")
find_package(VISP 3.5 REQUIRED COMPONENTS visp_core visp_visual_features visp_vs visp_detection)
set(CMAKE_CXX_STANDARD ${WMVS_SAVED_CXX_STANDARD})
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_FLAGS "${WMVS_SAVED_CXX_FLAGS}")
file(GLOB_RECURSE WMVS_DEPLOY_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
list(FILTER WMVS_DEPLOY_SOURCES EXCLUDE REGEX "/deploy/cli/")
add_library(wmvs_deploy STATIC ${WMVS_DEPLOY_SOURCES})
# ViSP 3.5's headers are not valid C++20 (vpArray2D declares constructors as vpArray2D<Type>(), which GCC 11+
# rejects in C++20 mode), so the translation units that include them compile as C++17 (the later -std wins);
# their own headers are ViSP-free, so everything else stays C++20. List every .cpp that includes ViSP here.
set_source_files_properties(
  ${CMAKE_CURRENT_SOURCE_DIR}/baselines/moment_vs.cpp ${CMAKE_CURRENT_SOURCE_DIR}/baselines/point_ibvs.cpp
  ${CMAKE_CURRENT_SOURCE_DIR}/baselines/tag_features.cpp PROPERTIES COMPILE_OPTIONS -std=c++17)
target_include_directories(wmvs_deploy PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(wmvs_deploy PUBLIC wmvs_nn wmvs_core ${OpenCV_LIBS} Eigen3::Eigen nlohmann_json::nlohmann_json)
# PRIVATE: no public header includes ViSP (pimpl), so consumers only link it, without its include paths.
target_link_libraries(wmvs_deploy PRIVATE visp_core visp_visual_features visp_vs visp_detection)

# The runtime: deploy/ and, through it, only the objects of nn/ and core/ it references (the inference
# kernels, GEMM, the safetensors container, config reading). tests/test_servo.cpp checks that no Tensor,
# tape, optimizer, training or HDF5 symbol reaches it.
add_executable(wmvs-servo ${CMAKE_CURRENT_SOURCE_DIR}/cli/servo_main.cpp)
target_link_libraries(wmvs-servo PRIVATE wmvs_deploy)
