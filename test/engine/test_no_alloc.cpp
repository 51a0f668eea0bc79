// After the first frame of a size, Detector::detect makes no heap allocation (DESIGN.md
// "Conventions"). Counted by interposing the C allocator for this test binary: every
// malloc/calloc/realloc/aligned allocation in the process (engine, Eigen, OpenCV, threads) goes
// through these wrappers, which forward to glibc's own __libc_* functions.
#include <gtest/gtest.h>

#include <atomic>
#include <cstdlib>
#include <vector>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "jfd3/detector.h"
#include "parity.h"

extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void* __libc_memalign(size_t, size_t);
void __libc_free(void*);
}

namespace {
std::atomic<bool> g_counting{false};
std::atomic<long> g_allocations{0};
inline void count() {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1);
}
}  // namespace

// Not under AddressSanitizer, whose allocator the glibc one must not be mixed with.
#if !defined(__SANITIZE_ADDRESS__)
extern "C" {
void* malloc(size_t n) {
  count();
  return __libc_malloc(n);
}
void* calloc(size_t n, size_t s) {
  count();
  return __libc_calloc(n, s);
}
void* realloc(void* p, size_t n) {
  count();
  return __libc_realloc(p, n);
}
void* memalign(size_t a, size_t n) {
  count();
  return __libc_memalign(a, n);
}
void* aligned_alloc(size_t a, size_t n) {
  count();
  return __libc_memalign(a, n);
}
int posix_memalign(void** out, size_t a, size_t n) {
  count();
  *out = __libc_memalign(a, n);
  return *out ? 0 : 12;  // ENOMEM
}
void free(void* p) { __libc_free(p); }
}
#endif

namespace {

TEST(NoAllocation, SteadyStateFrameLoop) {
#if defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "AddressSanitizer replaces the allocator: allocations are not counted";
#endif
  const cv::Mat sample = cv::imread(
      std::string(JFD3_SOURCE_DIR) + "/test/fixtures/IR_DRONE_025_f100.png", cv::IMREAD_GRAYSCALE);
  ASSERT_FALSE(sample.empty());
  cv::Mat frame16;
  sample.convertTo(frame16, CV_16U, 257.0);
  std::vector<jfd3::Precision> precisions = {jfd3::Precision::kFloat32};
  if (jfd3::precision_supported(jfd3::Precision::kBfloat16)) {
    precisions.push_back(jfd3::Precision::kBfloat16);
  }
  for (const jfd3::Precision precision : precisions) {
    jfd3::DetectorOptions o;
    o.model_path = jfd3::testing::golden_path("reference_model.safetensors");
    o.threads = 2;
    o.precision = precision;
    jfd3::Detector det(o);
    jfd3::DetectionResult r;
    for (const cv::Mat& frame : {sample, frame16}) {
      det.detect(frame, r);  // first frame of the size/format: plans and allocates
      g_allocations = 0;
      g_counting = true;
      for (int i = 0; i < 3; ++i) det.detect(frame, r);
      g_counting = false;
      EXPECT_EQ(g_allocations.load(), 0)
          << "heap allocations in 3 steady-state frames of type " << frame.type() << ", "
          << jfd3::precision_name(precision);
      EXPECT_FALSE(r.detections.empty());
    }
  }
}

}  // namespace
