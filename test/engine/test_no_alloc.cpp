// After the first frame of a size, Detector::detect makes no heap allocation (DESIGN.md
// "Conventions"), in fp32 and (where the CPU has it) bf16. Counted by alloc_counter.h: every
// allocation of the process (engine, Eigen, OpenCV, threads).
#include <gtest/gtest.h>

#include <atomic>
#include <cstdlib>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "alloc_counter.h"
#include "jfd3/detector.h"
#include "parity.h"

namespace {

// The counter itself: a vector's buffer is one allocation.
TEST(NoAllocation, TheCounterSeesAnAllocation) {
#if !defined(JFD3_COUNT_ALLOCATIONS)
  GTEST_SKIP() << "allocations are counted with glibc's allocator only (not under ASan)";
#endif
  std::vector<int>* kept = nullptr;
  EXPECT_EQ(allocations_during([&] { kept = new std::vector<int>(1000); }), 2);  // object + data
  delete kept;
}

TEST(NoAllocation, SteadyStateFrameLoop) {
#if !defined(JFD3_COUNT_ALLOCATIONS)
  GTEST_SKIP() << "allocations are counted with glibc's allocator only (not under ASan)";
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
      EXPECT_EQ(allocations_during([&] {
                  for (int i = 0; i < 3; ++i) det.detect(frame, r);
                }),
                0)
          << "heap allocations in 3 steady-state frames of type " << frame.type() << ", "
          << jfd3::precision_name(precision);
      EXPECT_FALSE(r.detections.empty());
    }
  }
}

}  // namespace
