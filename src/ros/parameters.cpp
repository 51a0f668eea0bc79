#include "jfd3_ros/parameters.h"

#include <sstream>

namespace jfd3_ros {
namespace {

template <typename T>
std::string text(const T& v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

// Appends a message and restores the default when `value` is outside [lo, hi] (open ends where
// lo_open / hi_open). Returns whether the value was kept.
template <typename T>
bool check_range(const char* name, T& value, T lo, T hi, T fallback,
                 std::vector<std::string>& problems, bool lo_open = false, bool hi_open = false) {
  const bool ok = (lo_open ? value > lo : value >= lo) && (hi_open ? value < hi : value <= hi);
  if (ok) return true;
  problems.push_back(std::string(name) + " = " + text(value) + " is out of range " +
                     (lo_open ? "(" : "[") + text(lo) + ", " + text(hi) + (hi_open ? ")" : "]") +
                     "; using " + text(fallback));
  value = fallback;
  return false;
}

void check_stretch(DetectorParams& p, const DetectorParams& d, std::vector<std::string>& problems) {
  bool ok = check_range("stretch_low_percent", p.stretch_low_percent, 0.0, 100.0,
                        d.stretch_low_percent, problems, false, true);
  ok = check_range("stretch_high_percent", p.stretch_high_percent, 0.0, 100.0,
                   d.stretch_high_percent, problems, true, false) &&
       ok;
  if (ok && p.stretch_low_percent >= p.stretch_high_percent) {
    problems.push_back("stretch_low_percent = " + text(p.stretch_low_percent) +
                       " must be below stretch_high_percent = " + text(p.stretch_high_percent) +
                       "; using " + text(d.stretch_low_percent) + " and " +
                       text(d.stretch_high_percent));
    p.stretch_low_percent = d.stretch_low_percent;
    p.stretch_high_percent = d.stretch_high_percent;
  }
}

void check_runtime_fields(DetectorParams& p, const DetectorParams& d,
                          std::vector<std::string>& problems) {
  check_range("score_threshold", p.score_threshold, 0.0, 1.0, d.score_threshold, problems);
  check_range("max_detections", p.max_detections, 1, 300, d.max_detections, problems);
  check_range("nms_iou", p.nms_iou, 0.0, 1.0, d.nms_iou, problems, false, true);
  check_stretch(p, d, problems);
}

}  // namespace

std::vector<std::string> validate(DetectorParams& p) {
  const DetectorParams d;
  std::vector<std::string> problems;
  check_range("threads", p.threads, 0, 256, d.threads, problems);
  jfd3::Precision precision;
  if (!jfd3::parse_precision(p.precision, &precision)) {
    problems.push_back("precision = '" + p.precision + "' is not one of fp32, bf16; using " +
                       d.precision);
    p.precision = d.precision;
  } else if (!jfd3::precision_supported(precision)) {
    problems.push_back(jfd3::precision_unsupported_reason(precision) + "; using " + d.precision);
    p.precision = d.precision;
  }
  check_runtime_fields(p, d, problems);
  if (p.input_size_policy != "stretch" && p.input_size_policy != "letterbox" &&
      p.input_size_policy != "native") {
    problems.push_back("input_size_policy = '" + p.input_size_policy +
                       "' is not one of stretch, letterbox, native; using " + d.input_size_policy);
    p.input_size_policy = d.input_size_policy;
  }
  bool size_ok = check_range("input_width", p.input_width, 0, 4096, 0, problems);
  size_ok = check_range("input_height", p.input_height, 0, 4096, 0, problems) && size_ok;
  if (size_ok && (p.input_width % 32 != 0 || p.input_height % 32 != 0 ||
                  (p.input_width == 0) != (p.input_height == 0))) {
    problems.push_back("input_width x input_height = " + text(p.input_width) + "x" +
                       text(p.input_height) +
                       " must be 0x0 (from the frame) or both positive multiples of 32; using 0x0");
    p.input_width = p.input_height = 0;
  }
  check_range("max_pixels", p.max_pixels, 1, 1 << 28, d.max_pixels, problems);
  check_range("crop_top_rows", p.crop_top_rows, 0, 64, 0, problems);
  check_range("crop_bottom_rows", p.crop_bottom_rows, 0, 64, 0, problems);
  check_range("tf_timeout", p.tf_timeout, 0.0, 1.0, d.tf_timeout, problems);
  check_range("marker_lifetime", p.marker_lifetime, 0.01, 60.0, d.marker_lifetime, problems);
  check_range("marker_length", p.marker_length, 0.0, 10000.0, d.marker_length, problems, true);
  check_range("stats_window", p.stats_window, 10, 10000, d.stats_window, problems);
  check_range("expected_rate", p.expected_rate, 0.0, 1000.0, d.expected_rate, problems);
  check_range("max_stamp_delay", p.max_stamp_delay, 0.0, 3600.0, d.max_stamp_delay, problems, true);
  return problems;
}

std::vector<std::string> check_runtime(const DetectorParams& candidate) {
  DetectorParams copy = candidate;
  std::vector<std::string> problems;
  check_runtime_fields(copy, DetectorParams{}, problems);
  return problems;
}

std::string describe(const DetectorParams& p) {
  std::ostringstream s;
  s << "  model = " << p.model << "\n"
    << "  threads = " << p.threads << (p.threads == 0 ? " (all hardware threads)" : "") << "\n"
    << "  precision = " << p.precision << "\n"
    << "  score_threshold = " << p.score_threshold << "\n"
    << "  max_detections = " << p.max_detections << "\n"
    << "  nms_iou = " << p.nms_iou << (p.nms_iou == 0 ? " (no NMS)" : "") << "\n"
    << "  stretch_low_percent = " << p.stretch_low_percent << "\n"
    << "  stretch_high_percent = " << p.stretch_high_percent << "\n"
    << "  input_size_policy = " << p.input_size_policy << "\n"
    << "  input_width x input_height = " << p.input_width << "x" << p.input_height
    << (p.input_width == 0 ? " (from the frame)" : "") << "\n"
    << "  max_pixels = " << p.max_pixels << "\n"
    << "  crop_top_rows = " << p.crop_top_rows << ", crop_bottom_rows = " << p.crop_bottom_rows
    << "\n"
    << "  lazy = " << (p.lazy ? "true" : "false") << "\n"
    << "  target_frame = '" << p.target_frame << "'"
    << (p.target_frame.empty() ? " (bearings in the camera frame)" : "") << "\n"
    << "  tf_timeout = " << p.tf_timeout << " s\n"
    << "  publish_detection_image = " << (p.publish_detection_image ? "true" : "false") << "\n"
    << "  publish_markers = " << (p.publish_markers ? "true" : "false") << "\n"
    << "  marker_lifetime = " << p.marker_lifetime << " s, marker_length = " << p.marker_length
    << " m\n"
    << "  stats_window = " << p.stats_window << " frames\n"
    << "  expected_rate = " << p.expected_rate << " Hz"
    << (p.expected_rate == 0 ? " (not checked)" : "") << "\n"
    << "  max_stamp_delay = " << p.max_stamp_delay << " s";
  return s.str();
}

jfd3::PreprocessOptions to_preprocess_options(const DetectorParams& p) {
  jfd3::PreprocessOptions o;
  o.stretch_low_percent = p.stretch_low_percent;
  o.stretch_high_percent = p.stretch_high_percent;
  o.resize = p.input_size_policy == "letterbox" ? jfd3::ResizePolicy::kLetterbox
                                                : jfd3::ResizePolicy::kStretch;
  o.input_h = p.input_height;
  o.input_w = p.input_width;
  o.max_pixels = p.max_pixels;
  return o;
}

jfd3::DetectorOptions to_detector_options(const DetectorParams& p) {
  jfd3::DetectorOptions o;
  o.model_path = p.model;
  o.threads = p.threads;
  if (!jfd3::parse_precision(p.precision, &o.precision)) o.precision = jfd3::Precision::kFloat32;
  o.score_threshold = static_cast<float>(p.score_threshold);
  o.max_detections = p.max_detections;
  o.nms_iou = static_cast<float>(p.nms_iou);
  o.preprocess = to_preprocess_options(p);
  return o;
}

}  // namespace jfd3_ros
