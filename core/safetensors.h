#pragma once
// Reading and writing the Hugging Face safetensors format:
//   8-byte little-endian header length N | N bytes of JSON, space-padded so the data starts 8-byte aligned |
//   raw little-endian data buffer.
// The JSON maps each tensor name to {"dtype": "F32", "shape": [...], "data_offsets": [begin, end]} (offsets
// relative to the start of the data buffer) and may hold "__metadata__": {string: string}.
//
// All load-time problems (missing or short file, bad header, unknown dtype, inconsistent offsets, truncated
// data, missing or mis-shaped tensors) throw std::runtime_error whose message starts with the file path.
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "core/safetensors_format.h"
#include "core/tensor.h"

namespace wm {

struct NamedTensor {
  std::string name;
  Tensor tensor;
};

// Writes the tensors (float32 as F32, float64 as F64, packed without gaps in the given order; non-contiguous
// tensors in logical row-major order) and string metadata. The file is written to "<path>.tmp.<pid>",
// fsync'ed and then renamed over `path`, so an existing file is either replaced whole or left untouched.
// Throws std::invalid_argument for bad input (undefined tensor, empty, duplicate or non-UTF-8 name, the
// reserved name "__metadata__") before touching the disk, std::runtime_error for I/O failures.
void save_safetensors(const std::string& path, const std::vector<NamedTensor>& tensors,
                      const std::map<std::string, std::string>& metadata = {});

struct SafetensorsFile {
  std::string path;                             // for error messages
  std::vector<NamedTensor> tensors;             // in data-buffer order
  std::vector<std::string> stored_dtypes;       // the file's dtype string for each entry of `tensors`
  std::map<std::string, std::string> metadata;  // "__metadata__", empty when absent

  bool has(const std::string& name) const;
  // Throws std::runtime_error "<path>: no tensor named '<name>'".
  const Tensor& get(const std::string& name) const;
  const std::string& stored_dtype(const std::string& name) const;
};

// Loads every tensor. F32 and F64 load as such; F16 and BF16 convert exactly to float32; the integer and
// BOOL dtypes load as float64 (exact for magnitudes below 2^53). F8 types are rejected as unsupported.
SafetensorsFile load_safetensors(const std::string& path);

// Copies file tensors into existing tensors by name. Every target must be present in the file with the same
// shape and dtype; with `strict`, file tensors that match no target are an error too. Nothing is written
// unless everything checks out. One error lists every problem, e.g.
//   "weights.safetensors: tensor 'enc.0.w' has shape (4,3), expected (4,4); missing tensors: 'enc.1.b'".
void load_into(const SafetensorsFile& f, const std::vector<NamedTensor>& targets, bool strict,
               const std::string& path_for_errors);

}  // namespace wm
