#pragma once
// Caching allocator for tensor storage. Training steps allocate the same sizes every iteration; handing
// blocks back to glibc would return them to the OS and every step would page-fault them in again, which
// is very expensive on these VMs. Freed blocks are kept in per-size free lists and reused instead. Blocks of
// 64 KB and more are carved from 2 MB-aligned mappings advised for transparent huge pages: a training step
// touches ~160 MB of activations, gradients and optimizer state (the encoder benchmark at batch 64), far more
// than the 4 KB-page TLB reach.
#include <cstddef>
#include <cstdint>
#include <memory>

namespace wm {

struct AllocatorStats {
  size_t bytes_in_use = 0;  // handed out and not yet released
  size_t bytes_cached = 0;  // released, held for reuse
  size_t peak_bytes_in_use = 0;
  uint64_t system_allocations = 0;  // blocks obtained from the OS (misses)
  uint64_t cache_hits = 0;
  size_t bytes_carved = 0;  // of the huge-page chunks, handed out at least once (in use or cached)
};

class CachingAllocator {
 public:
  static CachingAllocator& instance();
  // 64-byte aligned block of at least `bytes`; never returns nullptr (throws std::bad_alloc).
  void* allocate(size_t bytes);
  void release(void* p, size_t bytes);
  // Returns every cached block to the system (a huge-page chunk goes back once none of its blocks is in use).
  void empty_cache();
  AllocatorStats stats() const;
  // Whether blocks of at least `bytes` are carved from huge-page chunks (not in AddressSanitizer builds,
  // where malloc'd blocks keep their redzones).
  static bool carves(size_t bytes);
  // Rounded size actually reserved for a request (the size class).
  static size_t size_class(size_t bytes);

 private:
  CachingAllocator() = default;
  struct Impl;
  Impl& impl() const;
};

// One contiguous buffer of raw bytes from the caching allocator.
class Storage {
 public:
  explicit Storage(size_t bytes);
  ~Storage();
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;
  void* data() const { return data_; }
  size_t bytes() const { return bytes_; }

 private:
  void* data_;
  size_t bytes_;
};

// Tells glibc to keep freed memory instead of returning large blocks to the OS (mmap threshold and trim
// threshold raised). Libraries outside the engine (OpenCV, HDF5) allocate per call; on these VMs faulting
// those pages back in costs more than the work. Command-line tools call it first thing in main().
void keep_freed_memory();

}  // namespace wm
