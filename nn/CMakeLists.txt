# Modules with named parameters, built on the engine in core/.
file(GLOB_RECURSE WMVS_NN_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(wmvs_nn STATIC ${WMVS_NN_SOURCES})
target_link_libraries(wmvs_nn PUBLIC wmvs_core)
