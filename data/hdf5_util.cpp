#include "data/hdf5_util.h"

#include <cstdio>
#include <filesystem>

#include <stdexcept>

namespace wm::data::h5 {

std::recursive_mutex& mutex() {
  static std::recursive_mutex m;
  return m;
}

void quiet() {
  static std::once_flag once;
  std::call_once(once, [] { H5::Exception::dontPrint(); });
}

std::string describe(const H5::Exception& e) {
  std::string inner;
  H5Ewalk2(
      H5E_DEFAULT, H5E_WALK_UPWARD,
      [](unsigned n, const H5E_error2_t* d, void* out) -> herr_t {
        if (n == 0 && d && d->desc) *static_cast<std::string*>(out) = d->desc;
        return 0;
      },
      &inner);
  std::string msg = e.getFuncName().empty() ? e.getDetailMsg() : e.getFuncName() + ": " + e.getDetailMsg();
  if (!inner.empty() && msg.find(inner) == std::string::npos) msg += " (" + inner + ")";
  return msg;
}

std::string shape_str(const std::vector<hsize_t>& dims) {
  std::string s = "(";
  for (size_t i = 0; i < dims.size(); ++i) {
    if (i) s += ',';
    s += std::to_string(dims[i]);
  }
  return s + ")";
}

std::vector<hsize_t> dims_of(const H5::DataSet& ds) {
  H5::DataSpace sp = ds.getSpace();
  int rank = sp.getSimpleExtentNdims();
  std::vector<hsize_t> d(rank > 0 ? rank : 0);
  if (rank > 0) sp.getSimpleExtentDims(d.data());
  return d;
}

bool exists(const H5::Group& g, const std::string& name) {
  htri_t r = H5Lexists(g.getId(), name.c_str(), H5P_DEFAULT);
  return r > 0;
}

namespace {
H5::Attribute fresh_attr(H5::H5Object& obj, const std::string& name, const H5::DataType& type) {
  if (obj.attrExists(name)) obj.removeAttr(name);
  return obj.createAttribute(name, type, H5::DataSpace(H5S_SCALAR));
}
H5::Attribute open_attr(const H5::H5Object& obj, const std::string& name) {
  if (!obj.attrExists(name)) throw std::runtime_error("missing attribute '" + name + "'");
  return obj.openAttribute(name);
}
}  // namespace

void write_attr(H5::H5Object& obj, const std::string& name, const std::string& value) {
  H5::StrType st(H5::PredType::C_S1, H5T_VARIABLE);
  fresh_attr(obj, name, st).write(st, H5std_string(value));
}
void write_attr(H5::H5Object& obj, const std::string& name, int64_t value) {
  fresh_attr(obj, name, H5::PredType::STD_I64LE).write(H5::PredType::NATIVE_INT64, &value);
}
void write_attr(H5::H5Object& obj, const std::string& name, uint64_t value) {
  fresh_attr(obj, name, H5::PredType::STD_U64LE).write(H5::PredType::NATIVE_UINT64, &value);
}
void write_attr(H5::H5Object& obj, const std::string& name, double value) {
  fresh_attr(obj, name, H5::PredType::IEEE_F64LE).write(H5::PredType::NATIVE_DOUBLE, &value);
}

std::string read_attr_str(const H5::H5Object& obj, const std::string& name) {
  H5::Attribute a = open_attr(obj, name);
  if (a.getTypeClass() != H5T_STRING) throw std::runtime_error("attribute '" + name + "' is not a string");
  H5std_string s;
  a.read(a.getStrType(), s);
  return s;
}
int64_t read_attr_i64(const H5::H5Object& obj, const std::string& name) {
  H5::Attribute a = open_attr(obj, name);
  if (a.getTypeClass() != H5T_INTEGER) throw std::runtime_error("attribute '" + name + "' is not an integer");
  int64_t v = 0;
  a.read(H5::PredType::NATIVE_INT64, &v);
  return v;
}
uint64_t read_attr_u64(const H5::H5Object& obj, const std::string& name) {
  H5::Attribute a = open_attr(obj, name);
  if (a.getTypeClass() != H5T_INTEGER) throw std::runtime_error("attribute '" + name + "' is not an integer");
  uint64_t v = 0;
  a.read(H5::PredType::NATIVE_UINT64, &v);
  return v;
}
double read_attr_f64(const H5::H5Object& obj, const std::string& name) {
  H5::Attribute a = open_attr(obj, name);
  H5T_class_t c = a.getTypeClass();
  if (c != H5T_FLOAT && c != H5T_INTEGER)
    throw std::runtime_error("attribute '" + name + "' is not a number");
  double v = 0;
  a.read(H5::PredType::NATIVE_DOUBLE, &v);
  return v;
}

H5::DataSet write_f64(H5::Group& g, const std::string& name, const double* data, std::vector<hsize_t> dims) {
  H5::DataSpace sp(int(dims.size()), dims.data());
  H5::DataSet ds = g.createDataSet(name, H5::PredType::IEEE_F64LE, sp);
  if (sp.getSimpleExtentNpoints() > 0) ds.write(data, H5::PredType::NATIVE_DOUBLE);
  return ds;
}
H5::DataSet write_i64(H5::Group& g, const std::string& name, const std::vector<int64_t>& v) {
  hsize_t n = v.size();
  H5::DataSet ds = g.createDataSet(name, H5::PredType::STD_I64LE, H5::DataSpace(1, &n));
  if (n) ds.write(v.data(), H5::PredType::NATIVE_INT64);
  return ds;
}
H5::DataSet write_bytes(H5::Group& g, const std::string& name, const std::vector<uint8_t>& bytes) {
  hsize_t n = bytes.size();
  H5::DataSet ds = g.createDataSet(name, H5::PredType::STD_U8LE, H5::DataSpace(1, &n));
  if (n) ds.write(bytes.data(), H5::PredType::NATIVE_UINT8);
  return ds;
}
H5::DataSet write_vlen(H5::Group& g, const std::string& name,
                       const std::vector<std::vector<uint8_t>>& items) {
  hsize_t n = items.size();
  H5::VarLenType vt(H5::PredType::NATIVE_UINT8);
  H5::DataSet ds = g.createDataSet(name, vt, H5::DataSpace(1, &n));
  std::vector<hvl_t> buf(n);
  for (size_t i = 0; i < n; ++i) buf[i] = {items[i].size(), const_cast<uint8_t*>(items[i].data())};
  if (n) ds.write(buf.data(), vt);
  return ds;
}

std::vector<double> read_f64(const H5::DataSet& ds) {
  if (ds.getTypeClass() != H5T_FLOAT && ds.getTypeClass() != H5T_INTEGER)
    throw std::runtime_error("is not a numeric dataset");
  std::vector<double> v(ds.getSpace().getSimpleExtentNpoints());
  if (!v.empty()) ds.read(v.data(), H5::PredType::NATIVE_DOUBLE);
  return v;
}
std::vector<int64_t> read_i64(const H5::DataSet& ds) {
  if (ds.getTypeClass() != H5T_INTEGER) throw std::runtime_error("is not an integer dataset");
  std::vector<int64_t> v(ds.getSpace().getSimpleExtentNpoints());
  if (!v.empty()) ds.read(v.data(), H5::PredType::NATIVE_INT64);
  return v;
}
std::vector<uint8_t> read_bytes(const H5::DataSet& ds) {
  if (ds.getTypeClass() != H5T_INTEGER || ds.getDataType().getSize() != 1)
    throw std::runtime_error("is not a uint8 dataset");
  std::vector<uint8_t> v(ds.getSpace().getSimpleExtentNpoints());
  if (!v.empty()) ds.read(v.data(), H5::PredType::NATIVE_UINT8);
  return v;
}
std::vector<std::vector<uint8_t>> read_vlen(const H5::DataSet& ds) {
  if (ds.getTypeClass() != H5T_VLEN) throw std::runtime_error("is not a variable-length uint8 dataset");
  H5::VarLenType vt(H5::PredType::NATIVE_UINT8);
  H5::DataSpace sp = ds.getSpace();
  std::vector<hvl_t> buf(sp.getSimpleExtentNpoints());
  std::vector<std::vector<uint8_t>> out(buf.size());
  if (buf.empty()) return out;
  ds.read(buf.data(), vt);
  for (size_t i = 0; i < buf.size(); ++i) {
    const auto* p = static_cast<const uint8_t*>(buf[i].p);
    out[i].assign(p, p + buf[i].len);
  }
  H5Dvlen_reclaim(vt.getId(), sp.getId(), H5P_DEFAULT, buf.data());
  return out;
}

std::string traj_name(int64_t index) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%06lld", static_cast<long long>(index));
  return buf;
}

H5::H5File open_file(const std::string& path, unsigned flags) {
  if (!std::filesystem::exists(path)) throw std::runtime_error(path + ": no such file");
  htri_t is = H5Fis_hdf5(path.c_str());
  if (is <= 0) throw std::runtime_error(path + ": not an HDF5 file (no HDF5 signature)");
  try {
    return H5::H5File(path, flags);
  } catch (const H5::Exception& e) {
    throw std::runtime_error(path + ": cannot open (truncated or corrupt HDF5 file?): " + describe(e));
  }
}

}  // namespace wm::data::h5
