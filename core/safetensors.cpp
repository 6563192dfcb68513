#include "core/safetensors.h"

#include <cassert>
#include <cstring>
#include <set>
#include <stdexcept>
#include <unordered_map>

#include "core/autograd.h"
#include "core/parallel.h"

namespace wm {

namespace {

DType engine_dtype(SafetensorsKind k) {
  switch (k) {
    case SafetensorsKind::F64:
    case SafetensorsKind::Bool:
    case SafetensorsKind::U8:
    case SafetensorsKind::I8:
    case SafetensorsKind::U16:
    case SafetensorsKind::I16:
    case SafetensorsKind::U32:
    case SafetensorsKind::I32:
    case SafetensorsKind::U64:
    case SafetensorsKind::I64:
      return DType::F64;
    default:
      return DType::F32;
  }
}

// Widens `n` little-endian elements of kind `k` from `src` into `dst` (float32 or float64 per engine_dtype).
void convert(SafetensorsKind k, const uint8_t* src, void* dst, int64_t n) {
  auto widen = [&](auto tag, auto f) {
    using S = decltype(tag);
    using D = decltype(f(S{}));
    D* d = static_cast<D*>(dst);
    parallel_for(n, n * 4, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) {
        S s;
        std::memcpy(&s, src + i * sizeof(S), sizeof(S));
        d[i] = f(s);
      }
    });
  };
  switch (k) {
    case SafetensorsKind::F16:
      widen(uint16_t{}, [](uint16_t v) { return half_to_float(v); });
      break;
    case SafetensorsKind::BF16:
      widen(uint16_t{}, [](uint16_t v) { return bf16_to_float(v); });
      break;
    case SafetensorsKind::Bool:
      widen(uint8_t{}, [](uint8_t v) { return v ? 1.0 : 0.0; });
      break;
    case SafetensorsKind::U8:
      widen(uint8_t{}, [](uint8_t v) { return double(v); });
      break;
    case SafetensorsKind::I8:
      widen(int8_t{}, [](int8_t v) { return double(v); });
      break;
    case SafetensorsKind::U16:
      widen(uint16_t{}, [](uint16_t v) { return double(v); });
      break;
    case SafetensorsKind::I16:
      widen(int16_t{}, [](int16_t v) { return double(v); });
      break;
    case SafetensorsKind::U32:
      widen(uint32_t{}, [](uint32_t v) { return double(v); });
      break;
    case SafetensorsKind::I32:
      widen(int32_t{}, [](int32_t v) { return double(v); });
      break;
    case SafetensorsKind::U64:
      widen(uint64_t{}, [](uint64_t v) { return double(v); });
      break;
    case SafetensorsKind::I64:
      widen(int64_t{}, [](int64_t v) { return double(v); });
      break;
    default:
      assert(false && "convert: kind needs no conversion");
  }
}

std::string squote(const std::string& s) { return "'" + s + "'"; }

// Joins names as "'a', 'b', ... and N more".
std::string name_list(const std::vector<std::string>& names) {
  constexpr size_t kMax = 20;
  std::string s;
  for (size_t i = 0; i < names.size() && i < kMax; ++i) s += (i ? ", " : "") + squote(names[i]);
  if (names.size() > kMax) s += " and " + std::to_string(names.size() - kMax) + " more";
  return s;
}

}  // namespace

// ---------------------------------------------------------------------------------------------- save

void save_safetensors(const std::string& path, const std::vector<NamedTensor>& tensors,
                      const std::map<std::string, std::string>& metadata) {
  std::vector<Tensor> contiguous;  // keeps the bytes the blobs point at alive
  std::vector<SafetensorsBlob> blobs;
  contiguous.reserve(tensors.size());
  NoGradGuard ng;
  for (const NamedTensor& nt : tensors) {
    if (!nt.tensor.defined())
      throw std::invalid_argument("save_safetensors: " + path + ": tensor " + squote(nt.name) +
                                  " is undefined");
    contiguous.push_back(nt.tensor.detach().contiguous());
    const Tensor& c = contiguous.back();
    blobs.push_back({nt.name, c.dtype() == DType::F32 ? "F32" : "F64",
                     std::vector<int64_t>(c.shape().begin(), c.shape().end()), c.raw_data()});
  }
  write_safetensors(path, blobs, metadata, "save_safetensors");
}

// ---------------------------------------------------------------------------------------------- load

bool SafetensorsFile::has(const std::string& name) const {
  for (const NamedTensor& t : tensors)
    if (t.name == name) return true;
  return false;
}

const Tensor& SafetensorsFile::get(const std::string& name) const {
  for (const NamedTensor& t : tensors)
    if (t.name == name) return t.tensor;
  throw std::runtime_error(path + ": no tensor named " + squote(name));
}

const std::string& SafetensorsFile::stored_dtype(const std::string& name) const {
  for (size_t i = 0; i < tensors.size(); ++i)
    if (tensors[i].name == name) return stored_dtypes[i];
  throw std::runtime_error(path + ": no tensor named " + squote(name));
}

SafetensorsFile load_safetensors(const std::string& path) {
  const SafetensorsReader reader(path);
  SafetensorsFile f;
  f.path = path;
  f.metadata = reader.metadata();
  std::vector<uint8_t> scratch;
  for (const SafetensorsEntry& e : reader.entries()) {
    const DType dt = engine_dtype(e.dtype->kind);
    Tensor t = Tensor::empty(Shape(e.shape), dt);
    const bool direct = e.dtype->kind == SafetensorsKind::F32 || e.dtype->kind == SafetensorsKind::F64;
    void* dst = direct ? t.raw_data() : (scratch.resize(e.end - e.begin), scratch.data());
    reader.read(e, dst);
    if (!direct) convert(e.dtype->kind, scratch.data(), t.raw_data(), t.numel());
    f.tensors.push_back({e.name, std::move(t)});
    f.stored_dtypes.push_back(e.dtype->name);
  }
  return f;
}

// ---------------------------------------------------------------------------------------------- load_into

void load_into(const SafetensorsFile& f, const std::vector<NamedTensor>& targets, bool strict,
               const std::string& path_for_errors) {
  const std::string& path = path_for_errors.empty() ? f.path : path_for_errors;
  std::unordered_map<std::string, size_t> in_file;
  for (size_t i = 0; i < f.tensors.size(); ++i) in_file.emplace(f.tensors[i].name, i);
  std::set<std::string> wanted;
  std::vector<std::string> missing, unexpected, problems;
  std::vector<std::pair<const Tensor*, const Tensor*>> copies;  // (target, source)
  for (const NamedTensor& t : targets) {
    if (!t.tensor.defined())
      throw std::invalid_argument("load_into: " + path + ": target " + squote(t.name) + " is undefined");
    if (!wanted.insert(t.name).second)
      throw std::invalid_argument("load_into: " + path + ": duplicate target name " + squote(t.name));
    auto it = in_file.find(t.name);
    if (it == in_file.end()) {
      missing.push_back(t.name);
      continue;
    }
    const Tensor& src = f.tensors[it->second].tensor;
    if (src.shape() != t.tensor.shape())
      problems.push_back("tensor " + squote(t.name) + " has shape " + src.shape().str() + ", expected " +
                         t.tensor.shape().str());
    else if (src.dtype() != t.tensor.dtype())
      problems.push_back("tensor " + squote(t.name) + " loads as " + dtype_name(src.dtype()) + " (stored " +
                         f.stored_dtypes[it->second] + "), expected " + dtype_name(t.tensor.dtype()));
    else
      copies.emplace_back(&t.tensor, &src);
  }
  if (strict)
    for (const NamedTensor& nt : f.tensors)
      if (!wanted.count(nt.name)) unexpected.push_back(nt.name);
  if (!missing.empty()) problems.push_back("missing tensors: " + name_list(missing));
  if (!unexpected.empty()) problems.push_back("unexpected tensors: " + name_list(unexpected));
  if (!problems.empty()) {
    std::string msg = path + ": ";
    for (size_t i = 0; i < problems.size(); ++i) msg += (i ? "; " : "") + problems[i];
    throw std::runtime_error(msg);
  }
  NoGradGuard ng;
  for (auto& [dst, src] : copies) {
    Tensor d = *dst;
    d.copy_(*src);
  }
}

}  // namespace wm
