# The engine: tensors, memory pool, autograd, kernels, optimizers, serialization.
file(GLOB_RECURSE WMVS_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(wmvs_core STATIC ${WMVS_CORE_SOURCES})
target_link_libraries(wmvs_core PUBLIC Eigen3::Eigen OpenMP::OpenMP_CXX nlohmann_json::nlohmann_json)
