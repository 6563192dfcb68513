# Training stages and orchestration (data collection on the rig), and the `wmvs` command-line tool.
file(GLOB WMVS_TRAIN_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(wmvs_train STATIC ${WMVS_TRAIN_SOURCES})
target_link_libraries(wmvs_train PUBLIC wmvs_data wmvs_deploy wmvs_nn wmvs_core)

file(GLOB WMVS_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cli/*.cpp)
add_executable(wmvs ${WMVS_CLI_SOURCES})
target_link_libraries(wmvs PRIVATE wmvs_train)
