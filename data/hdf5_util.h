#pragma once
// Small helpers over the HDF5 1.10 C++ API shared by the raw dataset writer and reader (and the tests
// that build malformed files by hand). Everything here may throw H5::Exception; callers wrap it with
// h5_guard so the message names the file.
#include <H5Cpp.h>

#include <cstdint>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

namespace wm::data::h5 {

// The Debian serial HDF5 build is not thread-safe: every HDF5 call in this library runs under this lock.
std::recursive_mutex& mutex();
// Turns off HDF5's automatic error printing (once per process); errors reach the user as exceptions.
void quiet();
// The exception's message plus the innermost HDF5 error-stack entry (e.g. "truncated file: eof = …").
std::string describe(const H5::Exception& e);

std::string shape_str(const std::vector<hsize_t>& dims);  // "(5,6)"

// Trajectory group name "%06d", shared by the raw and the feature file layouts.
std::string traj_name(int64_t index);
// Opens an existing file; a missing file, one without the HDF5 signature and one HDF5 cannot open
// (truncated, corrupt) each get a std::runtime_error naming the path.
H5::H5File open_file(const std::string& path, unsigned flags);

// Runs f, turning HDF5 exceptions into std::runtime_error naming the file.
template <class F>
auto guard(const std::string& path, F&& f) -> decltype(f()) {
  try {
    return f();
  } catch (const H5::Exception& e) {
    throw std::runtime_error(path + ": HDF5 error: " + describe(e));
  }
}
std::vector<hsize_t> dims_of(const H5::DataSet& ds);
bool exists(const H5::Group& g, const std::string& name);  // H5Lexists on a direct child

void write_attr(H5::H5Object& obj, const std::string& name, const std::string& value);
void write_attr(H5::H5Object& obj, const std::string& name, int64_t value);
void write_attr(H5::H5Object& obj, const std::string& name, uint64_t value);
void write_attr(H5::H5Object& obj, const std::string& name, double value);
inline void write_attr(H5::H5Object& obj, const std::string& name, const char* value) {
  write_attr(obj, name, std::string(value));
}
inline void write_attr(H5::H5Object& obj, const std::string& name, int value) {
  write_attr(obj, name, int64_t(value));
}
std::string read_attr_str(const H5::H5Object& obj, const std::string& name);
int64_t read_attr_i64(const H5::H5Object& obj, const std::string& name);
uint64_t read_attr_u64(const H5::H5Object& obj, const std::string& name);
double read_attr_f64(const H5::H5Object& obj, const std::string& name);

// Contiguous float64 / int64 / uint8 arrays (images are already compressed, the numbers are small).
H5::DataSet write_f64(H5::Group& g, const std::string& name, const double* data, std::vector<hsize_t> dims);
H5::DataSet write_i64(H5::Group& g, const std::string& name, const std::vector<int64_t>& v);
H5::DataSet write_bytes(H5::Group& g, const std::string& name, const std::vector<uint8_t>& bytes);
// A (n,) dataset of variable-length uint8 sequences (one encoded image each).
H5::DataSet write_vlen(H5::Group& g, const std::string& name, const std::vector<std::vector<uint8_t>>& items);

std::vector<double> read_f64(const H5::DataSet& ds);
std::vector<int64_t> read_i64(const H5::DataSet& ds);
std::vector<uint8_t> read_bytes(const H5::DataSet& ds);
std::vector<std::vector<uint8_t>> read_vlen(const H5::DataSet& ds);

}  // namespace wm::data::h5
