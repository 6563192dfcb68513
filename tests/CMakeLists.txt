# One test executable per tests/test_*.cpp file, each registered with ctest.
if(WMVS_BUILD_TESTS)
  find_package(GTest REQUIRED)
  include(GoogleTest)
  file(GLOB WMVS_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
  foreach(src ${WMVS_TEST_SOURCES})
    get_filename_component(name ${src} NAME_WE)
    add_executable(${name} ${src})
    target_link_libraries(${name} PRIVATE wmvs_train wmvs_data wmvs_deploy wmvs_nn wmvs_core GTest::gtest_main
                                          GTest::gmock)
    # Tests may run the command-line tool as a user would.
    add_dependencies(${name} wmvs wmvs-servo)
    target_compile_definitions(${name} PRIVATE WMVS_SOURCE_DIR="${PROJECT_SOURCE_DIR}" WMVS_CLI="$<TARGET_FILE:wmvs>"
                                               WMVS_SERVO="$<TARGET_FILE:wmvs-servo>")
    # The tests of one executable share its scratch folder (<tmp>/wmvs_test_<name>… and fixtures built once
    # per build), so `ctest -j N` runs them one at a time; different executables still run in parallel.
    gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES RESOURCE_LOCK ${name})
  endforeach()
endif()

# Benchmarks are plain executables (never timed tests); see BENCHMARKS.md.
if(WMVS_BUILD_BENCHMARKS)
  file(GLOB WMVS_BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench/bench_*.cpp)
  foreach(src ${WMVS_BENCH_SOURCES})
    get_filename_component(name ${src} NAME_WE)
    add_executable(${name} ${src})
    target_link_libraries(${name} PRIVATE wmvs_train wmvs_data wmvs_deploy wmvs_nn wmvs_core)
  endforeach()
  # Preloaded by tests/bench/region_profile.py to time the OpenMP parallel regions of a benchmark.
  add_library(omp_region_timer SHARED ${CMAKE_CURRENT_SOURCE_DIR}/bench/omp_region_timer.cpp)
  target_link_libraries(omp_region_timer PRIVATE ${CMAKE_DL_LIBS})
  set_target_properties(omp_region_timer PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
endif()
