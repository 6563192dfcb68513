#pragma once
// The safetensors container without tensors: header parsing and validation, raw reads of each entry, and
// the atomic writer. The training engine (core/safetensors.h) builds Tensors on top of it; the deployment
// runtime reads its model file through it directly, so it links no Tensor, tape or optimizer code.
//
//   8-byte little-endian header length N | N bytes of JSON, space-padded so the data starts 8-byte aligned |
//   raw little-endian data buffer.
// The JSON maps each tensor name to {"dtype": "F32", "shape": [...], "data_offsets": [begin, end]} (offsets
// relative to the start of the data buffer) and may hold "__metadata__": {string: string}.
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace wm {

enum class SafetensorsKind { F32, F64, F16, BF16, Bool, U8, I8, U16, I16, U32, I32, U64, I64, Unsupported };

struct SafetensorsDType {
  const char* name;  // as written in the header: "F32", "BF16", ...
  SafetensorsKind kind;
  uint64_t size;  // bytes per element
};

// nullptr for a name the format does not define.
const SafetensorsDType* find_safetensors_dtype(const std::string& name);

struct SafetensorsEntry {
  std::string name;
  const SafetensorsDType* dtype = nullptr;
  std::vector<int64_t> shape;
  uint64_t begin = 0, end = 0;  // byte offsets into the data buffer
  int64_t numel() const;
};

// Opens a file and validates its whole header against the file size: every problem (missing or short file,
// bad header, unknown or unsupported dtype, offsets that disagree with the shape, overlap, truncated data)
// throws std::runtime_error whose message starts with the path.
class SafetensorsReader {
 public:
  explicit SafetensorsReader(const std::string& path);
  ~SafetensorsReader();
  SafetensorsReader(const SafetensorsReader&) = delete;
  SafetensorsReader& operator=(const SafetensorsReader&) = delete;

  const std::string& path() const { return path_; }
  const std::vector<SafetensorsEntry>& entries() const { return entries_; }  // in data-buffer order
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  const SafetensorsEntry* find(const std::string& name) const;  // nullptr when absent
  // Copies the entry's stored bytes (end - begin of them, little-endian, no conversion) to dst.
  void read(const SafetensorsEntry& entry, void* dst) const;

 private:
  std::string path_;
  int fd_ = -1;
  uint64_t data_start_ = 0;
  std::vector<SafetensorsEntry> entries_;
  std::map<std::string, std::string> metadata_;
};

struct SafetensorsBlob {
  std::string name;
  const char* dtype;  // "F32" or "F64"
  std::vector<int64_t> shape;
  const void* data;  // numel(shape) contiguous elements
};

// Writes the blobs (packed without gaps in the given order) and string metadata to "<path>.tmp.<pid>",
// fsyncs it and renames it over `path`, so an existing file is either replaced whole or left untouched.
// Throws std::invalid_argument for bad input (empty, duplicate or non-UTF-8 name, the reserved name
// "__metadata__", an unknown dtype) before touching the disk, std::runtime_error for I/O failures.
// `who` prefixes every message ("save_safetensors", "wmvs export").
void write_safetensors(const std::string& path, const std::vector<SafetensorsBlob>& blobs,
                       const std::map<std::string, std::string>& metadata, const std::string& who);

// IEEE binary16 and bfloat16 conversions. The widening ones are exact (subnormals, infinities and NaN
// payloads included); the narrowing ones round to nearest even and keep NaNs quiet.
float half_to_float(uint16_t h);
float bf16_to_float(uint16_t b);
uint16_t float_to_half(float f);
uint16_t float_to_bf16(float f);

}  // namespace wm
