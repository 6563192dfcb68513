#include "core/safetensors_format.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cerrno>
#include <cstring>
#include <nlohmann/json.hpp>
#include <set>
#include <stdexcept>

#include "core/shape.h"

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

// ---------------------------------------------------------------------------------------------- dtypes

namespace {

constexpr SafetensorsDType kDTypes[] = {
    {"F32", SafetensorsKind::F32, 4},
    {"F64", SafetensorsKind::F64, 8},
    {"F16", SafetensorsKind::F16, 2},
    {"BF16", SafetensorsKind::BF16, 2},
    {"BOOL", SafetensorsKind::Bool, 1},
    {"U8", SafetensorsKind::U8, 1},
    {"I8", SafetensorsKind::I8, 1},
    {"U16", SafetensorsKind::U16, 2},
    {"I16", SafetensorsKind::I16, 2},
    {"U32", SafetensorsKind::U32, 4},
    {"I32", SafetensorsKind::I32, 4},
    {"U64", SafetensorsKind::U64, 8},
    {"I64", SafetensorsKind::I64, 8},
    {"F8_E4M3", SafetensorsKind::Unsupported, 1},
    {"F8_E5M2", SafetensorsKind::Unsupported, 1},
};

// ---------------------------------------------------------------------------------------------- POSIX I/O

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

}  // namespace

const SafetensorsDType* find_safetensors_dtype(const std::string& name) {
  for (const SafetensorsDType& d : kDTypes)
    if (name == d.name) return &d;
  return nullptr;
}

int64_t SafetensorsEntry::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

// ---------------------------------------------------------------------------------------------- write

// ---------------------------------------------------------------------------------------------- save

void write_safetensors(const std::string& path, const std::vector<SafetensorsBlob>& blobs,
                       const std::map<std::string, std::string>& metadata, const std::string& who) {
  const std::string where = who + ": " + path + ": ";
  // Build and check the whole header before touching the disk.
  ojson header = ojson::object();
  if (!metadata.empty()) {
    ojson meta = ojson::object();
    for (const auto& [k, v] : metadata) meta[k] = v;
    header["__metadata__"] = std::move(meta);
  }
  std::set<std::string> seen;
  uint64_t offset = 0;
  std::vector<uint64_t> sizes;
  for (const SafetensorsBlob& nt : blobs) {
    if (nt.name.empty()) throw std::invalid_argument(where + "empty tensor name");
    if (nt.name == "__metadata__")
      throw std::invalid_argument(where + "tensor name '__metadata__' is reserved");
    const SafetensorsDType* dt = nt.dtype ? find_safetensors_dtype(nt.dtype) : nullptr;
    if (!dt || dt->kind == SafetensorsKind::Unsupported)
      throw std::invalid_argument(where + "tensor " + squote(nt.name) + " has no writable dtype");
    if (!seen.insert(nt.name).second)
      throw std::invalid_argument(where + "duplicate tensor name " + squote(nt.name));
    uint64_t numel = 1;
    ojson shape = ojson::array();
    for (int64_t d : nt.shape) {
      if (d < 0)
        throw std::invalid_argument(where + "tensor " + squote(nt.name) + " has a negative dimension");
      numel *= uint64_t(d);
      shape.push_back(d);
    }
    if (numel > 0 && !nt.data)
      throw std::invalid_argument(where + "tensor " + squote(nt.name) + " has no data");
    const uint64_t bytes = numel * dt->size;
    sizes.push_back(bytes);
    header[nt.name] =
        ojson{{"dtype", dt->name}, {"shape", std::move(shape)}, {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
  }
  std::string text;
  try {
    text = header.dump();
  } catch (const nlohmann::json::exception&) {
    // Only invalid UTF-8 makes dump() fail; name the culprit.
    for (const SafetensorsBlob& nt : blobs)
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
  for (size_t i = 0; i < blobs.size(); ++i)
    if (!write_all(tmp.fd, blobs[i].data, sizes[i])) fail("writing tensor " + squote(blobs[i].name));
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

// ---------------------------------------------------------------------------------------------- read

SafetensorsReader::SafetensorsReader(const std::string& path) : path_(path) {
  // Owned by the reader once the header checks out; closed here on any error.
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

  std::vector<SafetensorsEntry>& entries = entries_;
  for (const auto& [key, val] : header.items()) {
    if (key == "__metadata__") {
      if (!val.is_object()) load_fail(path, "__metadata__ is not a JSON object");
      for (const auto& [mk, mv] : val.items()) {
        if (!mv.is_string()) load_fail(path, "__metadata__ value for " + squote(mk) + " is not a string");
        metadata_[mk] = mv.get<std::string>();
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
    SafetensorsEntry e{key, find_safetensors_dtype(jd.get<std::string>()), {}, 0, 0};
    if (!e.dtype) load_fail(path, t + "unknown dtype " + squote(jd.get<std::string>()));
    if (e.dtype->kind == SafetensorsKind::Unsupported)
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
                          std::to_string(e.end - e.begin) + " bytes, but shape " + Shape(e.shape).str() +
                          " of " + e.dtype->name + " needs " + std::to_string(need));
    entries.push_back(std::move(e));
  }

  const uint64_t data_start = 8 + header_len, data_len = file_size - data_start;
  // Zero-size tensors sort before a tensor starting at the same offset, so they never count as overlapping.
  std::stable_sort(entries.begin(), entries.end(), [](const SafetensorsEntry& a, const SafetensorsEntry& b) {
    return a.begin != b.begin ? a.begin < b.begin : a.end < b.end;
  });
  for (size_t i = 0; i < entries.size(); ++i) {
    const SafetensorsEntry& e = entries[i];
    if (i > 0 && e.begin < entries[i - 1].end)
      load_fail(path, "tensors " + squote(entries[i - 1].name) + " " +
                          offsets_str(entries[i - 1].begin, entries[i - 1].end) + " and " + squote(e.name) +
                          " " + offsets_str(e.begin, e.end) + " overlap");
    if (e.end > data_len)
      load_fail(path, "tensor " + squote(e.name) + ": data_offsets " + offsets_str(e.begin, e.end) +
                          " extend past the end of the data buffer (" + std::to_string(data_len) +
                          " bytes; file truncated?)");
  }
  data_start_ = data_start;
  fd_ = in.fd;
  in.fd = -1;
}

SafetensorsReader::~SafetensorsReader() {
  if (fd_ >= 0) ::close(fd_);
}

const SafetensorsEntry* SafetensorsReader::find(const std::string& name) const {
  for (const SafetensorsEntry& e : entries_)
    if (e.name == name) return &e;
  return nullptr;
}

void SafetensorsReader::read(const SafetensorsEntry& e, void* dst) const {
  std::string err;
  const uint64_t bytes = e.end - e.begin;
  if (bytes > 0 && !pread_all(fd_, dst, bytes, data_start_ + e.begin, err))
    load_fail(path_, "reading tensor " + squote(e.name) + ": " + err);
}

}  // namespace wm
