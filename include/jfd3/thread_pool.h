// The engine's one explicit thread pool, owned by the Detector and sized by a parameter.
//
// parallel_for(n, fn, grain) cuts [0, n) into pieces of whole grains (at most kPiecesPerThread
// per thread) and runs fn(begin, end) on each; the threads, the caller among them, take pieces in
// turn from a shared counter until none is left, and the call returns when every piece is done.
// Why not one fixed share per thread: a gimbal computer runs other nodes beside the detector, and
// a thread that the OS has set aside for a few milliseconds held up every call until it came back
// with its share: with one busy process beside it, the 2-thread detector took longer than the
// 1-thread one (docs/performance.md, "Session 9"). Now the threads that run take its pieces.
// Every piece is cut the same way whoever runs it, and the kernels sum within an item in an order
// that does not depend on the cut, so results do not depend on which thread ran what.
//
// Between calls workers spin for a short while (100 µs) before they sleep on a condition
// variable, and the caller spins the same way before it sleeps waiting for them: a frame makes
// several hundred parallel_for calls a few tens of microseconds apart, and a futex sleep/wake on
// each of them cost more than the second thread gained on the small stages (docs/performance.md).
// A pool of 1 thread runs everything inline.
// parallel_for itself allocates nothing, so kernels may use it in the frame loop.
//
// parallel_for_chunks hands fn the index of the thread running the piece (0 = the caller), and
// scratch(t, n) is thread t's private buffer: a thread runs one piece at a time, so kernels tile
// their temporaries (im2col columns) through it instead of owning a whole-map buffer each (those
// buffers were 85 MB of the detector's 313 MB peak RSS at 640×512, docs/performance.md). Since
// any thread may run any piece, a kernel reserves its scratch for every thread before the call
// (reserve_scratch); otherwise a thread that happened to run none of a conv's pieces in the first
// frame would allocate in a later one.
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <type_traits>
#include <vector>

namespace jfd3 {

class ThreadPool {
 public:
  // threads <= 0 means all hardware threads.
  explicit ThreadPool(int threads = 1);
  ~ThreadPool();
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int size() const { return threads_; }

  // Pieces per thread: enough that the others can take over a stalled thread's share, few enough
  // that a piece stays long against what a claim and the kernel's set-up per piece cost (2 and 4
  // timed alike at 512×640, 2 threads; docs/performance.md, "Session 9").
  static constexpr int kPiecesPerThread = 2;

  // Runs fn(begin, end) over the pieces of [0, n) (whole multiples of `grain` items, but the last).
  template <typename Fn>
  void parallel_for(int64_t n, Fn&& fn, int64_t grain = 1) {
    if (n <= 0) return;
    if (pieces(n, grain) <= 1) {
      fn(int64_t{0}, n);
      return;
    }
    // A non-owning reference to the callable: run() returns only after every piece finished.
    using F = std::remove_reference_t<Fn>;
    auto thunk = [](void* ctx, int, int64_t b, int64_t e) { (*static_cast<F*>(ctx))(b, e); };
    run(n, grain, thunk, const_cast<void*>(static_cast<const void*>(&fn)));
  }

  // As parallel_for, but fn(thread, begin, end) also gets the index (< size()) of the thread that
  // runs the piece, for scratch(thread, ...).
  template <typename Fn>
  void parallel_for_chunks(int64_t n, Fn&& fn, int64_t grain = 1) {
    if (n <= 0) return;
    if (pieces(n, grain) <= 1) {
      fn(0, int64_t{0}, n);
      return;
    }
    using F = std::remove_reference_t<Fn>;
    auto thunk = [](void* ctx, int t, int64_t b, int64_t e) { (*static_cast<F*>(ctx))(t, b, e); };
    run(n, grain, thunk, const_cast<void*>(static_cast<const void*>(&fn)));
  }

  // The number of pieces parallel_for(n, ..., grain) cuts [0, n) into, and the longest one's
  // length (what a kernel sizes a per-piece scratch for).
  int64_t pieces(int64_t n, int64_t grain) const;
  int64_t max_piece(int64_t n, int64_t grain) const;

  // Every thread's scratch grown to at least `floats` floats. Call it from the thread that owns
  // the pool, between parallel calls (no piece is running then). Allocates only when a larger
  // request comes, i.e. in the first frame of a new input size.
  void reserve_scratch(int64_t floats);
  // Thread `thread`'s scratch of at least `floats` floats (64-byte aligned, contents unspecified).
  // Grows only when a larger request comes than any before (reserve_scratch first, so that this
  // never happens inside a call); a steady frame loop allocates nothing here. Valid until the
  // next call with the same thread.
  float* scratch(int thread, int64_t floats);
  // Bytes held by all scratch buffers (docs/performance.md reports it).
  int64_t scratch_bytes() const;

 private:
  using Thunk = void (*)(void*, int, int64_t, int64_t);
  struct FreeDeleter {
    void operator()(float* p) const { std::free(p); }
  };
  struct Scratch {
    std::unique_ptr<float[], FreeDeleter> data;
    int64_t capacity = 0;
  };
  // Whole grains in [0, n) (the last may be short), the units pieces are cut from; a grain of 0
  // or less counts as 1.
  static int64_t grains(int64_t n, int64_t grain) {
    return grain > 0 ? (n + grain - 1) / grain : n;
  }
  struct Job {
    int64_t n = 0, grain = 1, grains = 0, pieces = 0;
    Thunk thunk = nullptr;
    void* ctx = nullptr;
  };
  void run(int64_t n, int64_t grain, Thunk thunk, void* ctx);
  // Claims and runs pieces of job `generation` (low 32 bits) until none is left; `job` is the
  // thread's own copy of that job's parameters.
  void work(int thread, uint32_t generation, const Job& job);
  void worker_loop(int index);
  static void grow(Scratch& s, int64_t floats);

  int threads_ = 1;
  std::vector<std::thread> workers_;
  std::vector<Scratch> scratch_;  // one per thread, sized at construction, never resized
  std::mutex mutex_;
  std::condition_variable wake_;
  std::condition_variable done_;
  Job job_;                              // written under mutex_
  std::atomic<uint64_t> generation_{0};  // written under mutex_, read by the spinning phases too
  // The next unclaimed piece in the low 32 bits, the job's generation (low 32 bits) in the high
  // ones: a thread that read an older job's parameters cannot claim a piece of a newer one.
  std::atomic<uint64_t> next_{0};
  std::atomic<int64_t> done_pieces_{0};
  std::atomic<bool> stop_{false};
};

}  // namespace jfd3
