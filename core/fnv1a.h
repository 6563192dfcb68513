#pragma once
// FNV-1a, 64 bit: the one content digest behind every identity in the project (channel-map checksums,
// weights-file hashes, backbone identities, model-file checksums). Not cryptographic: it catches changed or
// corrupted content, not tampering.
#include <cstdint>
#include <cstdio>
#include <string>

namespace wm {

struct Fnv1a64 {
  uint64_t h = 1469598103934665603ULL;
  void add(const void* data, size_t n) {
    const auto* p = static_cast<const unsigned char*>(data);
    uint64_t v = h;
    for (size_t i = 0; i < n; ++i) v = (v ^ uint64_t(p[i])) * 1099511628211ULL;
    h = v;
  }
  template <class Vector>
  void add_elements(const Vector& v) {  // a contiguous container's element bytes
    add(v.data(), v.size() * sizeof(v[0]));
  }
  std::string hex() const {  // 16 lowercase hex digits
    char buf[17];
    std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(h));
    return buf;
  }
};

}  // namespace wm
