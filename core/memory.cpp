#include "core/memory.h"

#include <sys/mman.h>

#include <cassert>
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

namespace {

constexpr size_t kHugePage = size_t(2) << 20;
// Blocks from this size up are carved from huge-page chunks; smaller ones come from malloc.
constexpr size_t kChunkedMin = size_t(64) << 10;
// Virtual size of a chunk: pages are faulted in only where blocks are carved, so the untouched tail costs
// no memory.
constexpr size_t kChunkBytes = size_t(256) << 20;

#if defined(__SANITIZE_ADDRESS__)
constexpr bool kUseChunks = false;  // malloc'd blocks keep AddressSanitizer's redzones between tensors
#else
constexpr bool kUseChunks = true;
#endif

bool chunked(size_t cls) { return kUseChunks && cls >= kChunkedMin; }

struct Chunk {
  size_t bytes = 0;  // mapped length
  size_t used = 0;   // bump offset: bytes carved so far
  size_t live = 0;   // carved blocks currently handed out
};

// A 2 MB-aligned anonymous mapping marked for transparent huge pages, or nullptr.
char* map_chunk(size_t bytes) {
  void* raw = mmap(nullptr, bytes + kHugePage, PROT_READ | PROT_WRITE,
                   MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
  if (raw == MAP_FAILED) return nullptr;
  const uintptr_t start = reinterpret_cast<uintptr_t>(raw);
  const uintptr_t aligned = (start + kHugePage - 1) & ~uintptr_t(kHugePage - 1);
  if (aligned > start) munmap(raw, aligned - start);
  const uintptr_t tail = start + bytes + kHugePage - (aligned + bytes);
  if (tail > 0) munmap(reinterpret_cast<void*>(aligned + bytes), tail);
  // Advice only: where THP is off or no huge page is free, the chunk simply uses 4 KB pages.
  madvise(reinterpret_cast<void*>(aligned), bytes, MADV_HUGEPAGE);
  return reinterpret_cast<char*>(aligned);
}

}  // namespace

struct CachingAllocator::Impl {
  mutable std::mutex mu;
  std::map<size_t, std::vector<void*>> free_lists;  // size class -> cached blocks
  std::map<char*, Chunk> chunks;                    // base address -> chunk
  char* current = nullptr;                          // the chunk new blocks are carved from
  AllocatorStats stats;

  Chunk& chunk_of(void* p) {
    auto it = chunks.upper_bound(static_cast<char*>(p));
    assert(it != chunks.begin());
    --it;
    assert(static_cast<char*>(p) < it->first + it->second.bytes);
    return it->second;
  }

  // Carves `cls` bytes (a multiple of 64) from the current chunk, mapping a new one when it is full.
  void* carve(size_t cls) {
    Chunk* c = current ? &chunks[current] : nullptr;
    if (!c || c->bytes - c->used < cls) {
      const size_t bytes = std::max(kChunkBytes, (cls + kHugePage - 1) & ~(kHugePage - 1));
      char* base = map_chunk(bytes);
      if (!base) return nullptr;
      current = base;
      c = &chunks[base];
      c->bytes = bytes;
    }
    void* p = current + c->used;
    c->used += cls;
    ++c->live;
    return p;
  }

  // Unmaps every chunk with no block handed out, dropping its blocks from the free lists.
  void release_idle_chunks() {
    for (auto& [cls, blocks] : free_lists) {
      if (!chunked(cls)) continue;
      std::erase_if(blocks, [&](void* p) {
        if (chunk_of(p).live != 0) return false;
        stats.bytes_cached -= cls;
        return true;
      });
    }
    for (auto it = chunks.begin(); it != chunks.end();) {
      if (it->second.live != 0) {
        ++it;
        continue;
      }
      munmap(it->first, it->second.bytes);
      if (it->first == current) current = nullptr;
      it = chunks.erase(it);
    }
  }
};

CachingAllocator& CachingAllocator::instance() {
  static CachingAllocator a;
  return a;
}

CachingAllocator::Impl& CachingAllocator::impl() const {
  static Impl* i = new Impl();  // leaked on purpose: tensors may die during static destruction
  return *i;
}

bool CachingAllocator::carves(size_t bytes) { return chunked(size_class(bytes)); }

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
  const size_t cls = size_class(bytes);
  Impl& s = impl();
  void* p = nullptr;
  {
    std::lock_guard<std::mutex> lock(s.mu);
    auto it = s.free_lists.find(cls);
    if (it != s.free_lists.end() && !it->second.empty()) {
      p = it->second.back();
      it->second.pop_back();
      if (chunked(cls)) ++s.chunk_of(p).live;
      s.stats.bytes_cached -= cls;
      ++s.stats.cache_hits;
    } else if (chunked(cls)) {
      p = s.carve(cls);
      if (!p) {
        s.release_idle_chunks();
        p = s.carve(cls);
        if (!p) throw std::bad_alloc();
      }
      ++s.stats.system_allocations;
    }
    if (p) {
      s.stats.bytes_in_use += cls;
      s.stats.peak_bytes_in_use = std::max(s.stats.peak_bytes_in_use, s.stats.bytes_in_use);
      return p;
    }
  }
  p = std::aligned_alloc(64, (cls + 63) & ~size_t(63));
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
  const size_t cls = size_class(bytes);
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  if (chunked(cls)) --s.chunk_of(p).live;
  s.free_lists[cls].push_back(p);
  s.stats.bytes_in_use -= cls;
  s.stats.bytes_cached += cls;
}

void CachingAllocator::empty_cache() {
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  for (auto& [cls, blocks] : s.free_lists) {
    if (chunked(cls)) continue;
    for (void* p : blocks) std::free(p);
    s.stats.bytes_cached -= cls * blocks.size();
    blocks.clear();
  }
  s.release_idle_chunks();
  std::erase_if(s.free_lists, [](const auto& entry) { return entry.second.empty(); });
}

AllocatorStats CachingAllocator::stats() const {
  Impl& s = impl();
  std::lock_guard<std::mutex> lock(s.mu);
  AllocatorStats out = s.stats;
  for (const auto& [base, c] : s.chunks) out.bytes_carved += c.used;
  return out;
}

Storage::Storage(size_t bytes) : data_(CachingAllocator::instance().allocate(bytes)), bytes_(bytes) {}
Storage::~Storage() { CachingAllocator::instance().release(data_, bytes_); }

}  // namespace wm
