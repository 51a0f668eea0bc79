// libFuzzer target: jfd3::Preprocessor::run (src/core/preprocess.cpp) on arbitrary cv::Mat
// frames: any depth (8U/8S/16U/16S/32S/32F/64F) and 1-4 channels (the unsupported ones must be
// refused with jfd3::Error), sizes 1..192 per side, continuous or a view into a larger image
// (as a telemetry crop is), any pixel values (NaN/Inf in float frames), and any options the
// tools and the nodelet accept (0 <= low < high <= 100 percent, stretch or letterbox, a fixed
// input size or none, a pixel limit).
// Invariants on success: the model input is [3, in_h, in_w] with every value in [0, 1]; the
// mapping is finite and positive; and the result does not depend on what the preprocessor saw
// before (run, run another frame, run again: the same bytes), which is what the per-size caches
// must guarantee.
#include <fuzzer/FuzzedDataProvider.h>

#include <cmath>
#include <cstring>
#include <vector>

#include <opencv2/core.hpp>

#include "fuzz_common.h"
#include "jfd3/error.h"
#include "jfd3/preprocess.h"
#include "jfd3/tensor.h"

namespace {

cv::Mat make_frame(FuzzedDataProvider& in) {
  static const int kAccepted[] = {CV_8UC1, CV_8UC3, CV_16UC1, CV_32FC1};
  static const int kDepths[] = {CV_8U, CV_8S, CV_16U, CV_16S, CV_32S, CV_32F, CV_64F};
  int type;
  if (in.ConsumeIntegralInRange<int>(0, 7) != 0) {
    type = kAccepted[in.ConsumeIntegralInRange<int>(0, 3)];
  } else {
    type = CV_MAKETYPE(kDepths[in.ConsumeIntegralInRange<int>(0, 6)],
                       in.ConsumeIntegralInRange<int>(1, 4));
  }
  const int rows = in.ConsumeIntegralInRange<int>(1, 192);
  const int cols = in.ConsumeIntegralInRange<int>(1, 192);
  const bool view = in.ConsumeBool();
  const int pad_r = view ? in.ConsumeIntegralInRange<int>(0, 8) : 0;
  const int pad_c = view ? in.ConsumeIntegralInRange<int>(1, 8) : 0;
  const bool finite_floats = in.ConsumeIntegralInRange<int>(0, 3) != 0;
  cv::Mat parent(rows + pad_r, cols + pad_c, type);
  // Pixel bytes: the rest of the input, repeated; zeros if there is none.
  const std::vector<uint8_t> bytes = in.ConsumeRemainingBytes<uint8_t>();
  uint8_t* p = parent.data;
  const size_t n = parent.total() * parent.elemSize();
  for (size_t i = 0; i < n; ++i) p[i] = bytes.empty() ? 0 : bytes[i % bytes.size()];
  if (finite_floats && parent.depth() == CV_32F) {
    float* f = parent.ptr<float>();
    for (size_t i = 0; i < parent.total() * parent.channels(); ++i) {
      if (!std::isfinite(f[i])) f[i] = static_cast<float>(i % 977) - 300.0f;
    }
  }
  if (!view) return parent;
  return parent(cv::Rect(pad_c / 2, pad_r / 2, cols, rows));
}

jfd3::PreprocessOptions make_options(FuzzedDataProvider& in) {
  jfd3::PreprocessOptions o;
  o.stretch_low_percent = in.ConsumeFloatingPointInRange<double>(0.0, 99.0);
  o.stretch_high_percent = in.ConsumeFloatingPointInRange<double>(o.stretch_low_percent, 100.0);
  if (o.stretch_high_percent <= o.stretch_low_percent) o.stretch_high_percent = 100.0;
  o.resize = in.ConsumeBool() ? jfd3::ResizePolicy::kLetterbox : jfd3::ResizePolicy::kStretch;
  if (in.ConsumeIntegralInRange<int>(0, 3) == 0) {
    o.input_h = in.ConsumeIntegralInRange<int64_t>(1, 320);
    o.input_w = in.ConsumeIntegralInRange<int64_t>(1, 320);
  }
  if (in.ConsumeIntegralInRange<int>(0, 7) == 0) {
    o.max_pixels = in.ConsumeIntegralInRange<int64_t>(1, 1 << 28);
  }
  return o;
}

void check_output(const jfd3::Tensor& out, const jfd3::InputMapping& map) {
  FUZZ_CHECK(out.shape().rank == 3 && out.dim(0) == 3 && out.dim(1) > 0 && out.dim(2) > 0);
  const float* v = out.data();
  for (int64_t i = 0; i < out.numel(); ++i) FUZZ_CHECK(v[i] >= 0.0f && v[i] <= 1.0f);
  for (double s : {map.scale_x, map.scale_y}) FUZZ_CHECK(std::isfinite(s) && s > 0);
  for (double o : {map.offset_x, map.offset_y}) FUZZ_CHECK(std::isfinite(o));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  FuzzedDataProvider in(data, size);
  const jfd3::PreprocessOptions options = make_options(in);
  const cv::Mat frame = make_frame(in);
  jfd3::Preprocessor pre(options);
  jfd3::Tensor first;
  jfd3::InputMapping map;
  try {
    map = pre.run(frame, first);
  } catch (const jfd3::Error&) {
    return 0;
  }
  check_output(first, map);
  // Something else in between (another size and type), then the same frame again.
  cv::Mat other(7, 45, CV_16UC1);
  cv::RNG rng(12345);
  rng.fill(other, cv::RNG::UNIFORM, 0, 65536);
  jfd3::Tensor scratch;
  try {
    (void)pre.run(other, scratch);
  } catch (const jfd3::Error&) {  // over a small max_pixels
  }
  jfd3::Tensor second;
  pre.run(frame, second);
  FUZZ_CHECK(second.shape() == first.shape());
  FUZZ_CHECK(std::memcmp(first.data(), second.data(), sizeof(float) * first.numel()) == 0);
  return 0;
}
