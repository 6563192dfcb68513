# The raw dataset layer: HDF5 trajectory files (layout: data/README.md), the folder importer, summaries.
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs)
find_package(HDF5 REQUIRED COMPONENTS C CXX)
file(GLOB WMVS_DATA_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(wmvs_data STATIC ${WMVS_DATA_SOURCES})
target_include_directories(wmvs_data PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(wmvs_data PUBLIC wmvs_deploy wmvs_core ${OpenCV_LIBS} nlohmann_json::nlohmann_json
  hdf5::hdf5_cpp hdf5::hdf5)
