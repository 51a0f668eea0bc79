// Counts the heap allocations made inside a window, to check that a prepared forward() or a
// steady frame loop allocates nothing. Every malloc-family entry point of the process is
// interposed and forwarded to glibc's own (__libc_*), so operator new, Tensor's aligned buffers,
// Eigen's, OpenCV's and the threads' allocations are all counted.
//
// The interposed functions are definitions: include this header from exactly one source file of
// a test binary (each engine test is its own binary). Not under AddressSanitizer, whose
// allocator the glibc one must not be mixed with: there allocations_during() returns -1.
#pragma once

#include <atomic>
#include <cstddef>

#if defined(__GLIBC__) && !defined(__SANITIZE_ADDRESS__)
#define JFD3_COUNT_ALLOCATIONS 1
extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void* __libc_memalign(size_t, size_t);
void __libc_free(void*);
}

namespace jfd3_test_alloc {
inline std::atomic<bool> counting{false};
inline std::atomic<long> allocations{0};
// Out of line so that a debugger can break on it to find the caller.
__attribute__((noinline)) inline void seen() { allocations.fetch_add(1); }
inline void count() {
  if (counting.load(std::memory_order_relaxed)) seen();
}
}  // namespace jfd3_test_alloc

extern "C" {
void* malloc(size_t n) {
  jfd3_test_alloc::count();
  return __libc_malloc(n);
}
void* calloc(size_t n, size_t s) {
  jfd3_test_alloc::count();
  return __libc_calloc(n, s);
}
void* realloc(void* p, size_t n) {
  jfd3_test_alloc::count();
  return __libc_realloc(p, n);
}
void* memalign(size_t a, size_t n) {
  jfd3_test_alloc::count();
  return __libc_memalign(a, n);
}
void* aligned_alloc(size_t a, size_t n) {
  jfd3_test_alloc::count();
  return __libc_memalign(a, n);
}
int posix_memalign(void** out, size_t a, size_t n) {
  jfd3_test_alloc::count();
  *out = __libc_memalign(a, n);
  return *out != nullptr ? 0 : 12;  // ENOMEM
}
void free(void* p) { __libc_free(p); }
}
#endif

// Heap allocations made by fn() (-1 where they cannot be counted).
template <typename Fn>
long allocations_during(Fn&& fn) {
#if defined(JFD3_COUNT_ALLOCATIONS)
  jfd3_test_alloc::allocations = 0;
  jfd3_test_alloc::counting = true;
  fn();
  jfd3_test_alloc::counting = false;
  return jfd3_test_alloc::allocations.load();
#else
  fn();
  return -1;
#endif
}
