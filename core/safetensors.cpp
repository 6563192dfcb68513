#include "core/safetensors.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cassert>
#include <cerrno>
#include <cstring>
#include <nlohmann/json.hpp>
#include <set>
#include <stdexcept>
#include <unordered_map>

#include "core/autograd.h"
#include "core/parallel.h"

namespace wm {

static_assert(std::endian::native == std::endian::little, "safetensors I/O assumes a little-endian host");

using ojson = nlohmann::ordered_json;

// ---------------------------------------------------------------------------------------------- half floats

float half_to_float(uint16_t h) {
  uint32_t sign = uint32_t(h & 0x8000u) << 16;
  uint32_t e = (h >> 10) & 0x1fu, m = h & 0x3ffu;
  if (e == 0x1f) return std::bit_cast<float>(sign | 0x7f800000u | (m << 13));  // inf, NaN (payload kept)
  if (e == 0) {
    // Zero or subnormal: m * 2^-24, exact in float32.
    float v = float(m) * 0x1p-24f;
    return sign ? -v : v;
  }
  return std::bit_cast<float>(sign | ((e + 112) << 23) | (m << 13));  // rebias 15 -> 127
}

float bf16_to_float(uint16_t b) { return std::bit_cast<float>(uint32_t(b) << 16); }

uint16_t float_to_half(float f) {
  uint32_t x = std::bit_cast<uint32_t>(f);
  uint16_t sign = uint16_t((x >> 16) & 0x8000u);
  uint32_t ax = x & 0x7fffffffu;
  if (ax > 0x7f800000u) return sign | 0x7e00u | uint16_t((ax >> 13) & 0x3ffu);  // NaN, forced quiet
  if (ax >= 0x47800000u) return sign | 0x7c00u;                                 // >= 65536 (or inf): inf
  uint32_t e = ax >> 23;
  if (e < 102) return sign;  // below half the smallest subnormal (2^-25): rounds to zero
  uint32_t m = (ax & 0x7fffffu) | 0x800000u;
  if (e < 113) {
    // Half subnormal: value / 2^-24 = m >> (126 - e), rounded to nearest even.
    uint32_t shift = 126 - e, q = m >> shift, rem = m & ((1u << shift) - 1), half = 1u << (shift - 1);
    if (rem > half || (rem == half && (q & 1))) ++q;
    return sign | uint16_t(q);  // q == 0x400 is correctly the smallest normal
  }
  uint32_t h = ((e - 112) << 10) | ((m & 0x7fffffu) >> 13), rem = m & 0x1fffu;
  if (rem > 0x1000u || (rem == 0x1000u && (h & 1))) ++h;  // a carry into the exponent is still correct
  return sign | uint16_t(h);
}

uint16_t float_to_bf16(float f) {
  uint32_t x = std::bit_cast<uint32_t>(f);
  if ((x & 0x7fffffffu) > 0x7f800000u) return uint16_t((x >> 16) | 0x40u);
  x += 0x7fffu + ((x >> 16) & 1u);
  return uint16_t(x >> 16);
}

namespace {

// ---------------------------------------------------------------------------------------------- dtypes

enum class Kind { F32, F64, F16, BF16, Bool, U8, I8, U16, I16, U32, I32, U64, I64, Unsupported };

struct DTypeInfo {
  const char* name;
  Kind kind;
  uint64_t size;
};

constexpr DTypeInfo kDTypes[] = {
    {"F32", Kind::F32, 4},
    {"F64", Kind::F64, 8},
    {"F16", Kind::F16, 2},
    {"BF16", Kind::BF16, 2},
    {"BOOL", Kind::Bool, 1},
    {"U8", Kind::U8, 1},
    {"I8", Kind::I8, 1},
    {"U16", Kind::U16, 2},
    {"I16", Kind::I16, 2},
    {"U32", Kind::U32, 4},
    {"I32", Kind::I32, 4},
    {"U64", Kind::U64, 8},
    {"I64", Kind::I64, 8},
    {"F8_E4M3", Kind::Unsupported, 1},
    {"F8_E5M2", Kind::Unsupported, 1},
};

const DTypeInfo* find_dtype(const std::string& name) {
  for (const DTypeInfo& d : kDTypes)
    if (name == d.name) return &d;
  return nullptr;
}

DType engine_dtype(Kind k) {
  switch (k) {
    case Kind::F64:
    case Kind::Bool:
    case Kind::U8:
    case Kind::I8:
    case Kind::U16:
    case Kind::I16:
    case Kind::U32:
    case Kind::I32:
    case Kind::U64:
    case Kind::I64:
      return DType::F64;
    default:
      return DType::F32;
  }
}

// Widens `n` little-endian elements of kind `k` from `src` into `dst` (float32 or float64 per engine_dtype).
void convert(Kind k, const uint8_t* src, void* dst, int64_t n) {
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
    case Kind::F16:
      widen(uint16_t{}, [](uint16_t v) { return half_to_float(v); });
      break;
    case Kind::BF16:
      widen(uint16_t{}, [](uint16_t v) { return bf16_to_float(v); });
      break;
    case Kind::Bool:
      widen(uint8_t{}, [](uint8_t v) { return v ? 1.0 : 0.0; });
      break;
    case Kind::U8:
      widen(uint8_t{}, [](uint8_t v) { return double(v); });
      break;
    case Kind::I8:
      widen(int8_t{}, [](int8_t v) { return double(v); });
      break;
    case Kind::U16:
      widen(uint16_t{}, [](uint16_t v) { return double(v); });
      break;
    case Kind::I16:
      widen(int16_t{}, [](int16_t v) { return double(v); });
      break;
    case Kind::U32:
      widen(uint32_t{}, [](uint32_t v) { return double(v); });
      break;
    case Kind::I32:
      widen(int32_t{}, [](int32_t v) { return double(v); });
      break;
    case Kind::U64:
      widen(uint64_t{}, [](uint64_t v) { return double(v); });
      break;
    case Kind::I64:
      widen(int64_t{}, [](int64_t v) { return double(v); });
      break;
    default:
      assert(false && "convert: kind needs no conversion");
  }
}

// ---------------------------------------------------------------------------------------------- POSIX I/O

std::string errno_str() { return std::strerror(errno); }

struct Fd {
  int fd = -1;
  ~Fd() {
    if (fd >= 0) ::close(fd);
  }
};

// Reads exactly `n` bytes at `offset`; false on EOF.
bool pread_all(int fd, void* buf, uint64_t n, uint64_t offset, std::string& err) {
  char* p = static_cast<char*>(buf);
  while (n > 0) {
    ssize_t r = ::pread(fd, p, std::min<uint64_t>(n, 1u << 30), off_t(offset));
    if (r < 0) {
      if (errno == EINTR) continue;
      err = errno_str();
      return false;
    }
    if (r == 0) {
      err = "unexpected end of file";
      return false;
    }
    p += r, n -= uint64_t(r), offset += uint64_t(r);
  }
  return true;
}

bool write_all(int fd, const void* buf, uint64_t n) {
  const char* p = static_cast<const char*>(buf);
  while (n > 0) {
    ssize_t w = ::write(fd, p, std::min<uint64_t>(n, 1u << 30));
    if (w < 0) {
      if (errno == EINTR) continue;
      return false;
    }
    p += w, n -= uint64_t(w);
  }
  return true;
}

[[noreturn]] void load_fail(const std::string& path, const std::string& msg) {
  throw std::runtime_error(path + ": " + msg);
}

bool valid_utf8(const std::string& s) {
  try {
    (void)ojson(s).dump();
    return true;
  } catch (const nlohmann::json::exception&) {
    return false;
  }
}

std::string squote(const std::string& s) { return "'" + s + "'"; }

std::string offsets_str(uint64_t b, uint64_t e) {
  return "[" + std::to_string(b) + "," + std::to_string(e) + "]";
}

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
  const std::string where = "save_safetensors: " + path + ": ";
  // Build and check the whole header before touching the disk.
  ojson header = ojson::object();
  if (!metadata.empty()) {
    ojson meta = ojson::object();
    for (const auto& [k, v] : metadata) meta[k] = v;
    header["__metadata__"] = std::move(meta);
  }
  std::set<std::string> seen;
  uint64_t offset = 0;
  for (const NamedTensor& nt : tensors) {
    if (nt.name.empty()) throw std::invalid_argument(where + "empty tensor name");
    if (nt.name == "__metadata__")
      throw std::invalid_argument(where + "tensor name '__metadata__' is reserved");
    if (!nt.tensor.defined())
      throw std::invalid_argument(where + "tensor " + squote(nt.name) + " is undefined");
    if (!seen.insert(nt.name).second)
      throw std::invalid_argument(where + "duplicate tensor name " + squote(nt.name));
    uint64_t bytes = uint64_t(nt.tensor.numel()) * dtype_size(nt.tensor.dtype());
    ojson shape = ojson::array();
    for (int64_t d : nt.tensor.shape()) shape.push_back(d);
    header[nt.name] = ojson{{"dtype", nt.tensor.dtype() == DType::F32 ? "F32" : "F64"},
                            {"shape", std::move(shape)},
                            {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
  }
  std::string text;
  try {
    text = header.dump();
  } catch (const nlohmann::json::exception&) {
    // Only invalid UTF-8 makes dump() fail; name the culprit.
    for (const NamedTensor& nt : tensors)
      if (!valid_utf8(nt.name))
        throw std::invalid_argument(where + "tensor name is not valid UTF-8: " +
                                    ojson(nt.name).dump(-1, ' ', true, ojson::error_handler_t::replace));
    throw std::invalid_argument(where + "metadata is not valid UTF-8");
  }
  text.append((8 - text.size() % 8) % 8, ' ');  // the data buffer starts 8-byte aligned
  uint8_t len_bytes[8];
  for (int i = 0; i < 8; ++i) len_bytes[i] = uint8_t(uint64_t(text.size()) >> (8 * i));

  // Removes the temporary on every early exit (I/O error or exception) unless it was renamed into place.
  struct TmpFile {
    std::string path;
    int fd = -1;
    bool renamed = false;
    ~TmpFile() {
      if (fd >= 0) ::close(fd);
      if (!renamed) ::unlink(path.c_str());
    }
  } tmp{path + ".tmp." + std::to_string(::getpid())};
  tmp.fd = ::open(tmp.path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (tmp.fd < 0) {
    tmp.renamed = true;  // not ours to remove
    throw std::runtime_error(where + "cannot create temporary file " + tmp.path + ": " + errno_str());
  }
  auto fail = [&](const std::string& what) {
    throw std::runtime_error(where + what + ": " + errno_str() + " (existing file left untouched)");
  };
  if (!write_all(tmp.fd, len_bytes, 8) || !write_all(tmp.fd, text.data(), text.size()))
    fail("writing header");
  for (const NamedTensor& nt : tensors) {
    Tensor c;
    {
      NoGradGuard ng;
      c = nt.tensor.detach().contiguous();
    }
    if (!write_all(tmp.fd, c.raw_data(), uint64_t(c.numel()) * dtype_size(c.dtype())))
      fail("writing tensor " + squote(nt.name));
  }
  if (::fsync(tmp.fd) != 0) fail("fsync of " + tmp.path);
  const int fd = tmp.fd;
  tmp.fd = -1;
  if (::close(fd) != 0) fail("closing " + tmp.path);
  if (::rename(tmp.path.c_str(), path.c_str()) != 0) fail("renaming " + tmp.path);
  tmp.renamed = true;
  // Make the rename itself durable (best effort: not every filesystem allows fsync on a directory).
  size_t slash = path.find_last_of('/');
  std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  Fd d;
  d.fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (d.fd >= 0) (void)::fsync(d.fd);
}

// ---------------------------------------------------------------------------------------------- load

bool SafetensorsFile::has(const std::string& name) const {
  for (const NamedTensor& nt : tensors)
    if (nt.name == name) return true;
  return false;
}

const Tensor& SafetensorsFile::get(const std::string& name) const {
  for (const NamedTensor& nt : tensors)
    if (nt.name == name) return nt.tensor;
  throw std::runtime_error(path + ": no tensor named " + squote(name));
}

const std::string& SafetensorsFile::stored_dtype(const std::string& name) const {
  for (size_t i = 0; i < tensors.size(); ++i)
    if (tensors[i].name == name) return stored_dtypes[i];
  throw std::runtime_error(path + ": no tensor named " + squote(name));
}

SafetensorsFile load_safetensors(const std::string& path) {
  Fd in;
  in.fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (in.fd < 0) load_fail(path, "cannot open: " + errno_str());
  struct stat st;
  if (::fstat(in.fd, &st) != 0) load_fail(path, "cannot stat: " + errno_str());
  if (!S_ISREG(st.st_mode)) load_fail(path, "not a regular file");
  const uint64_t file_size = uint64_t(st.st_size);
  if (file_size < 8)
    load_fail(path,
              "file is " + std::to_string(file_size) + " bytes, too short for the 8-byte header length");
  std::string err;
  uint8_t len_bytes[8];
  if (!pread_all(in.fd, len_bytes, 8, 0, err)) load_fail(path, "reading header length: " + err);
  uint64_t header_len = 0;
  for (int i = 0; i < 8; ++i) header_len |= uint64_t(len_bytes[i]) << (8 * i);
  if (header_len > file_size - 8)
    load_fail(path, "header length " + std::to_string(header_len) + " exceeds the file size (" +
                        std::to_string(file_size) + " bytes)");
  constexpr uint64_t kMaxHeader = 100u << 20;  // the reference implementation's limit
  if (header_len > kMaxHeader)
    load_fail(path, "header length " + std::to_string(header_len) + " exceeds 100 MB");
  std::string text(header_len, '\0');
  if (!pread_all(in.fd, text.data(), header_len, 8, err)) load_fail(path, "reading header: " + err);
  if (text.empty() || text[0] != '{') load_fail(path, "malformed JSON header: it does not start with '{'");

  std::set<std::string> keys;
  std::string duplicate;
  ojson::parser_callback_t on_event = [&](int depth, ojson::parse_event_t event, ojson& parsed) {
    if (event == ojson::parse_event_t::key && depth == 1 && !keys.insert(parsed.get<std::string>()).second &&
        duplicate.empty())
      duplicate = parsed.get<std::string>();
    return true;
  };
  ojson header;
  try {
    header = ojson::parse(text, on_event);
  } catch (const nlohmann::json::exception& e) {
    load_fail(path, std::string("malformed JSON header: ") + e.what());
  }
  if (!header.is_object()) load_fail(path, "malformed JSON header: not an object");
  if (!duplicate.empty()) load_fail(path, "duplicate key " + squote(duplicate) + " in header");

  struct Entry {
    std::string name;
    const DTypeInfo* dtype;
    Shape shape;
    uint64_t begin, end;
  };
  std::vector<Entry> entries;
  SafetensorsFile f;
  f.path = path;
  for (const auto& [key, val] : header.items()) {
    if (key == "__metadata__") {
      if (!val.is_object()) load_fail(path, "__metadata__ is not a JSON object");
      for (const auto& [mk, mv] : val.items()) {
        if (!mv.is_string()) load_fail(path, "__metadata__ value for " + squote(mk) + " is not a string");
        f.metadata[mk] = mv.get<std::string>();
      }
      continue;
    }
    const std::string t = "tensor " + squote(key) + ": ";
    if (!val.is_object()) load_fail(path, t + "entry is not a JSON object");
    auto field = [&](const char* name) -> const ojson& {
      auto it = val.find(name);
      if (it == val.end()) load_fail(path, t + "missing \"" + name + "\"");
      return *it;
    };
    const ojson& jd = field("dtype");
    if (!jd.is_string()) load_fail(path, t + "\"dtype\" is not a string");
    Entry e{key, find_dtype(jd.get<std::string>()), Shape{}, 0, 0};
    if (!e.dtype) load_fail(path, t + "unknown dtype " + squote(jd.get<std::string>()));
    if (e.dtype->kind == Kind::Unsupported)
      load_fail(path, t + "dtype " + std::string(e.dtype->name) + " is not supported");
    const ojson& js = field("shape");
    if (!js.is_array()) load_fail(path, t + "\"shape\" is not an array");
    if (js.size() > size_t(kMaxDims))
      load_fail(path, t + "shape has " + std::to_string(js.size()) + " dimensions, at most " +
                          std::to_string(kMaxDims) + " are supported");
    uint64_t numel = 1;
    for (const ojson& d : js) {
      if (!d.is_number_unsigned())
        load_fail(path, t + "shape " + js.dump() + " has an entry that is not a non-negative integer");
      uint64_t v = d.get<uint64_t>();
      if (v > uint64_t(INT64_MAX) || __builtin_mul_overflow(numel, v, &numel))
        load_fail(path, t + "shape " + js.dump() + " is too large");
      e.shape.push_back(int64_t(v));
    }
    uint64_t need;
    if (__builtin_mul_overflow(numel, e.dtype->size, &need))
      load_fail(path, t + "shape " + js.dump() + " is too large");
    const ojson& jo = field("data_offsets");
    if (!jo.is_array() || jo.size() != 2 || !jo[0].is_number_unsigned() || !jo[1].is_number_unsigned())
      load_fail(path, t + "\"data_offsets\" " + jo.dump() + " is not a pair of non-negative integers");
    e.begin = jo[0].get<uint64_t>(), e.end = jo[1].get<uint64_t>();
    if (e.begin > e.end)
      load_fail(path, t + "data_offsets " + offsets_str(e.begin, e.end) + " end before they begin");
    if (e.end - e.begin != need)
      load_fail(path, t + "data_offsets " + offsets_str(e.begin, e.end) + " hold " +
                          std::to_string(e.end - e.begin) + " bytes, but shape " + e.shape.str() + " of " +
                          e.dtype->name + " needs " + std::to_string(need));
    entries.push_back(std::move(e));
  }

  const uint64_t data_start = 8 + header_len, data_len = file_size - data_start;
  // Zero-size tensors sort before a tensor starting at the same offset, so they never count as overlapping.
  std::stable_sort(entries.begin(), entries.end(), [](const Entry& a, const Entry& b) {
    return a.begin != b.begin ? a.begin < b.begin : a.end < b.end;
  });
  for (size_t i = 0; i < entries.size(); ++i) {
    const Entry& e = entries[i];
    if (i > 0 && e.begin < entries[i - 1].end)
      load_fail(path, "tensors " + squote(entries[i - 1].name) + " " +
                          offsets_str(entries[i - 1].begin, entries[i - 1].end) + " and " + squote(e.name) +
                          " " + offsets_str(e.begin, e.end) + " overlap");
    if (e.end > data_len)
      load_fail(path, "tensor " + squote(e.name) + ": data_offsets " + offsets_str(e.begin, e.end) +
                          " extend past the end of the data buffer (" + std::to_string(data_len) +
                          " bytes; file truncated?)");
  }

  std::vector<uint8_t> scratch;
  for (const Entry& e : entries) {
    DType dt = engine_dtype(e.dtype->kind);
    Tensor t = Tensor::empty(e.shape, dt);
    uint64_t bytes = e.end - e.begin;
    bool direct = (e.dtype->kind == Kind::F32 && dt == DType::F32) || e.dtype->kind == Kind::F64;
    void* dst = direct ? t.raw_data() : (scratch.resize(bytes), scratch.data());
    if (bytes > 0 && !pread_all(in.fd, dst, bytes, data_start + e.begin, err))
      load_fail(path, "reading tensor " + squote(e.name) + ": " + err);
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
