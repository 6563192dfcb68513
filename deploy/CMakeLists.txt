# Robot and camera interfaces, RM75 kinematics, the simulated rig, drivers, and the runtime.
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs calib3d video videoio aruco)
file(GLOB_RECURSE WMVS_DEPLOY_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
list(FILTER WMVS_DEPLOY_SOURCES EXCLUDE REGEX "/deploy/cli/")
add_library(wmvs_deploy STATIC ${WMVS_DEPLOY_SOURCES})
target_include_directories(wmvs_deploy PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(wmvs_deploy PUBLIC wmvs_nn wmvs_core ${OpenCV_LIBS} Eigen3::Eigen nlohmann_json::nlohmann_json)

# The runtime: deploy/ and, through it, only the objects of nn/ and core/ it references (the inference
# kernels, GEMM, the safetensors container, config reading). tests/test_servo.cpp checks that no Tensor,
# tape, optimizer, training or HDF5 symbol reaches it.
add_executable(wmvs-servo ${CMAKE_CURRENT_SOURCE_DIR}/cli/servo_main.cpp)
target_link_libraries(wmvs-servo PRIVATE wmvs_deploy)
