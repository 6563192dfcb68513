#include "core/memory.h"

#include <cstdlib>
#include <map>
#include <mutex>
#include <new>
#include <vector>

#include <malloc.h>

namespace wm {

void keep_freed_memory() {
  mallopt(M_MMAP_THRESHOLD, 512 << 20);
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
}

struct CachingAllocator::Impl {
  mutable std::mutex mu;
  std::map<size_t, std::vector<void*>> free_lists;  // size class -> cached blocks
  AllocatorStats stats;
};

CachingAllocator& CachingAllocator::instance() {
  static CachingAllocator a;
  return a;
}

CachingAllocator::Impl& CachingAllocator::impl() const {
  static Impl* i = new Impl();  // leaked on purpose: tensors may die during static destruction
  return *i;
}

size_t CachingAllocator::size_class(size_t bytes) {
  if (bytes == 0) bytes = 1;
  // Small blocks in 256-byte steps; larger ones in eighths of their power of two, so a reuse wastes at
  // most 12.5 % while similar sizes still share a class.
  if (bytes <= 4096) return (bytes + 255) & ~size_t(255);
  size_t p = 1;
  while (p * 2 <= bytes) p *= 2;
  size_t step = p / 8;
  return (bytes + step - 1) / step * step;
}

void* CachingAllocator::allocate(size_t bytes) {
  size_t cls = size_class(bytes);
  Impl& s = impl();
  {
    std::lock_guard<std::mutex> lock(s.mu);
    auto it = s.free_lists.find(cls);
    if (it != s.free_lists.end() && !it->second.empty()) {
      void* p = it->second.back();
      it->second.pop_back();
      s.stats.bytes_cached -= cls;
      s.stats.bytes_in_use += cls;
      s.stats.peak_bytes_in_use = std::max(s.stats.peak_bytes_in_use, s.stats.bytes_in_use);
      ++s.stats.cache_hits;
      return p;
    }
  }
  void* p = std::aligned_alloc(64, (cls + 63) & ~size_t(63));
  if (!p) {
    empty_cache();
    p = std::aligned_alloc(64, (cls + 63) & ~size_t(63));
    if (!p) throw std::bad_alloc();
  }
  std::lock_guard<std::mutex> lock(s.mu);
  s.stats.bytes_in_use += cls;
  s.stats.peak_bytes_in_use = std::max(s.stats.peak_bytes_in_use, s.stats.bytes_in_use);
  ++s.stats.system_allocations;
  return p;
}

void CachingAllocator::release(void* p, size_t bytes) {
  if (!p) return;
  size_t cls = size_class(bytes);
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  s.free_lists[cls].push_back(p);
  s.stats.bytes_in_use -= cls;
  s.stats.bytes_cached += cls;
}

void CachingAllocator::empty_cache() {
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  for (auto& [cls, blocks] : s.free_lists) {
    for (void* p : blocks) std::free(p);
    s.stats.bytes_cached -= cls * blocks.size();
  }
  s.free_lists.clear();
}

AllocatorStats CachingAllocator::stats() const {
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  return s.stats;
}

Storage::Storage(size_t bytes) : data_(CachingAllocator::instance().allocate(bytes)), bytes_(bytes) {}
Storage::~Storage() { CachingAllocator::instance().release(data_, bytes_); }

}  // namespace wm
