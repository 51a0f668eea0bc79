// jfd3_detect: run a JFD3 model on image files, folders or videos, or on every image of a COCO
// ground-truth file, and write COCO results JSON (optionally annotated images).
//
//   jfd3_detect [--model FILE] [--threads N] [--out DT.json] [--annotate DIR] INPUT...
//   jfd3_detect --coco GT.json --image-root DIR --out DT.json [--model FILE] [--threads N]
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "jfd3/data/cli.h"
#include "jfd3/data/coco.h"
#include "jfd3/data/json_io.h"
#include "jfd3/detector.h"
#include "jfd3/error.h"

namespace fs = std::filesystem;
using jfd3::data::ArgCursor;
using jfd3::data::UsageError;

namespace {

const char* kUsage =
    "usage: jfd3_detect [options] INPUT...        INPUT: image (png/jpg/tif), folder or video\n"
    "       jfd3_detect --coco GT.json --image-root DIR --out DT.json [options]\n"
    "options:\n"
    "  --model FILE         jfd3 .safetensors model (default: the shipped model)\n"
    "  --threads N          worker threads (default: all cores)\n"
    "  --precision P        fp32 (default) or bf16: the conv and linear GEMMs (AVX512-BF16)\n"
    "  --out FILE           COCO results JSON (default: detections.json)\n"
    "  --annotate DIR       also write each frame with its boxes as PNG into DIR\n"
    "  --threshold T        keep detections with score >= T in the JSON (default 0)\n"
    "  --draw-threshold T   draw detections with score >= T (default 0.3)\n"
    "  --max-detections N   per frame (default 100, as COCO AP uses)\n"
    "  --nms IOU            per-class NMS at IoU > IOU, in (0, 1) (default: none, the paper's "
    "way)\n"
    "  --size HxW           fixed model input size (default: the frame's, rounded to 32)\n"
    "  --letterbox          keep the aspect ratio when resizing (default: stretch)\n"
    "  --stretch LO,HI      16-bit percentile stretch in percent (default 1,99.9)\n"
    "  --video-step N       use every N-th video frame (default 1)\n"
    "  --quiet              no per-frame lines\n";

struct Options {
  std::string model = JFD3_DEFAULT_MODEL;
  int threads = 0;
  jfd3::Precision precision = jfd3::Precision::kFloat32;
  std::string out = "detections.json";
  std::string annotate;
  float threshold = 0.0f, draw_threshold = 0.3f;
  int max_detections = 100;
  float nms_iou = 0.0f;
  jfd3::PreprocessOptions pre;
  int video_step = 1;
  bool quiet = false;
  std::string coco_gt, image_root;
  std::vector<std::string> inputs;
};

Options parse(int argc, char** argv) {
  Options o;
  ArgCursor args(argc, argv);
  while (!args.done()) {
    const std::string a = args.take();
    if (a == "--model")
      o.model = args.value(a);
    else if (a == "--threads")
      o.threads = static_cast<int>(args.integer(a));
    else if (a == "--precision") {
      const std::string v = args.value(a);
      if (!jfd3::parse_precision(v, &o.precision)) {
        throw UsageError{"--precision: fp32 or bf16, got '" + v + "'"};
      }
    } else if (a == "--out")
      o.out = args.value(a);
    else if (a == "--annotate")
      o.annotate = args.value(a);
    else if (a == "--threshold")
      o.threshold = static_cast<float>(args.number(a));
    else if (a == "--draw-threshold")
      o.draw_threshold = static_cast<float>(args.number(a));
    else if (a == "--max-detections")
      o.max_detections = static_cast<int>(args.integer(a));
    else if (a == "--nms")
      o.nms_iou = static_cast<float>(args.number(a));
    else if (a == "--video-step")
      o.video_step = static_cast<int>(args.integer(a));
    else if (a == "--letterbox")
      o.pre.resize = jfd3::ResizePolicy::kLetterbox;
    else if (a == "--quiet")
      o.quiet = true;
    else if (a == "--coco")
      o.coco_gt = args.value(a);
    else if (a == "--image-root")
      o.image_root = args.value(a);
    else if (a == "--size") {
      const std::string v = args.value(a);
      int h = 0, w = 0;
      if (std::sscanf(v.c_str(), "%dx%d", &h, &w) != 2 || h <= 0 || w <= 0 || h % 32 || w % 32) {
        throw UsageError{"--size: expected HxW with multiples of 32, got '" + v + "'"};
      }
      o.pre.input_h = h;
      o.pre.input_w = w;
    } else if (a == "--stretch") {
      const std::string v = args.value(a);
      double lo = 0, hi = 0;
      if (std::sscanf(v.c_str(), "%lf,%lf", &lo, &hi) != 2 || !(0 <= lo && lo < hi && hi <= 100)) {
        throw UsageError{"--stretch: expected LO,HI percentages with 0 <= LO < HI <= 100"};
      }
      o.pre.stretch_low_percent = lo;
      o.pre.stretch_high_percent = hi;
    } else if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      std::exit(0);
    } else if (!a.empty() && a[0] == '-') {
      throw UsageError{"unknown option '" + a + "'"};
    } else {
      o.inputs.push_back(a);
    }
  }
  if (o.threads < 0) throw UsageError{"--threads: expected N >= 0"};
  if (o.max_detections < 1 || o.max_detections > 300) throw UsageError{"--max-detections: 1..300"};
  if (!(o.nms_iou > 0.0f && o.nms_iou < 1.0f) && o.nms_iou != 0.0f) {
    throw UsageError{"--nms: an IoU in (0, 1)"};
  }
  if (o.video_step < 1) throw UsageError{"--video-step: expected N >= 1"};
  if (o.coco_gt.empty() == o.inputs.empty()) {
    throw UsageError{o.coco_gt.empty() ? "no INPUT given" : "--coco takes no INPUT arguments"};
  }
  return o;
}

bool has_extension(const fs::path& p, std::initializer_list<const char*> exts) {
  std::string e = p.extension().string();
  std::transform(e.begin(), e.end(), e.begin(), ::tolower);
  return std::any_of(exts.begin(), exts.end(), [&](const char* x) { return e == x; });
}

bool is_image(const fs::path& p) {
  return has_extension(p, {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".pnm"});
}
bool is_video(const fs::path& p) {
  return has_extension(p, {".mp4", ".avi", ".mkv", ".mov", ".webm", ".mpg", ".m4v"});
}

// One unit of work: an image file, or a video (all its frames).
struct Source {
  std::string path;
  bool video = false;
  int64_t image_id = 0;  // COCO mode: the ground truth's id
};

// A display copy of any accepted frame: 8-bit BGR.
cv::Mat to_display(const cv::Mat& frame) {
  cv::Mat grey8, bgr;
  if (frame.depth() == CV_8U) {
    grey8 = frame;
  } else {
    cv::normalize(frame, grey8, 0, 255, cv::NORM_MINMAX, CV_8U);
  }
  if (grey8.channels() == 1)
    cv::cvtColor(grey8, bgr, cv::COLOR_GRAY2BGR);
  else
    bgr = grey8.clone();
  return bgr;
}

void draw(cv::Mat& bgr, const jfd3::DetectionResult& r, const jfd3::ModelInfo& info, float thr) {
  for (const jfd3::Detection& d : r.detections) {
    if (d.score < thr) continue;
    const cv::Scalar colour(0, 255, 0);
    cv::rectangle(bgr, cv::Point2f(d.x_min, d.y_min), cv::Point2f(d.x_max, d.y_max), colour, 1);
    char label[96];
    std::snprintf(label, sizeof label, "%s %.2f", info.class_names[d.class_id].c_str(), d.score);
    cv::putText(bgr, label, cv::Point2f(d.x_min, std::max(10.0f, d.y_min - 3)),
                cv::FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv::LINE_AA);
  }
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

double mean(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return v.empty() ? 0 : s / v.size();
}

int run(const Options& o) {
  // Sources and, in COCO mode, the category ids of the model's classes (matched by name).
  std::vector<Source> sources;
  std::map<int, int64_t> category_of_class;
  jfd3::DetectorOptions dopt;
  dopt.model_path = o.model;
  if (!fs::exists(o.model)) {
    throw jfd3::Error(o.model, "model file not found (pass --model FILE.safetensors)");
  }
  dopt.threads = o.threads;
  dopt.precision = o.precision;
  dopt.score_threshold = o.threshold;
  dopt.max_detections = o.max_detections;
  dopt.nms_iou = o.nms_iou;
  dopt.preprocess = o.pre;
  jfd3::Detector detector(dopt);
  const jfd3::ModelInfo& info = detector.model_info();

  if (!o.coco_gt.empty()) {
    const jfd3::data::CocoDataset gt = jfd3::data::read_coco_gt(o.coco_gt);
    for (std::size_t c = 0; c < info.class_names.size(); ++c) {
      for (const auto& cat : gt.categories) {
        if (cat.name == info.class_names[c]) category_of_class[static_cast<int>(c)] = cat.id;
      }
    }
    if (category_of_class.empty()) {
      throw jfd3::Error(o.coco_gt, "none of the model's classes is a category of the ground truth");
    }
    for (const auto& img : gt.images) {
      sources.push_back({jfd3::data::join_path(o.image_root, img.file_name), false, img.id});
    }
  } else {
    int64_t next_id = 1;
    for (const std::string& in : o.inputs) {
      const fs::path p(in);
      if (fs::is_directory(p)) {
        std::vector<std::string> files;
        for (const auto& e : fs::directory_iterator(p)) {
          if (e.is_regular_file() && is_image(e.path())) files.push_back(e.path().string());
        }
        std::sort(files.begin(), files.end());
        for (const auto& f : files) sources.push_back({f, false, next_id++});
      } else if (is_video(p)) {
        sources.push_back({in, true, next_id});
        next_id += 1000000;  // frame k of the video gets id base + k
      } else if (fs::exists(p)) {
        sources.push_back({in, false, next_id++});
      } else {
        throw jfd3::Error(in, "no such file or folder");
      }
    }
    for (std::size_t c = 0; c < info.class_names.size(); ++c) {
      category_of_class[static_cast<int>(c)] = static_cast<int64_t>(c) + 1;
    }
  }
  std::cerr << "jfd3_detect: model " << o.model << " (" << info.arch << ", classes";
  for (const auto& n : info.class_names) std::cerr << " " << n;
  std::cerr << "), " << detector.threads() << " threads, " << sources.size() << " inputs\n";

  nlohmann::json results = nlohmann::json::array();
  std::vector<double> stage[8];
  int64_t frames = 0, kept = 0, failures = 0;
  jfd3::DetectionResult r;
  const auto start = std::chrono::steady_clock::now();
  auto last_report = start;

  auto process = [&](const cv::Mat& frame, int64_t image_id, const std::string& name,
                     int64_t frame_index) {
    try {
      detector.detect(frame, r);
    } catch (const jfd3::Error& e) {
      std::cerr << name << ": " << e.what() << "\n";
      ++failures;
      return;
    }
    ++frames;
    const jfd3::StageTimes& t = r.times;
    const double v[8] = {t.preprocess, t.fdd,     t.stem_fsgm,   t.backbone,
                         t.encoder,    t.decoder, t.postprocess, t.total()};
    for (int i = 0; i < 8; ++i) stage[i].push_back(v[i]);
    int shown = 0;
    for (const jfd3::Detection& d : r.detections) {
      const auto category = category_of_class.find(d.class_id);
      if (category == category_of_class.end()) continue;  // a class the ground truth lacks
      nlohmann::json rec = {{"image_id", image_id},
                            {"category_id", category->second},
                            {"bbox", {d.x_min, d.y_min, d.x_max - d.x_min, d.y_max - d.y_min}},
                            {"score", d.score}};
      if (o.coco_gt.empty()) {
        rec["file_name"] = name;
        if (frame_index >= 0) rec["frame"] = frame_index;
      }
      results.push_back(std::move(rec));
      ++kept;
      shown += d.score >= o.draw_threshold;
    }
    if (!o.quiet) {
      std::printf("%s%s: %lldx%lld, %.1f ms, %d >= %.2f", name.c_str(),
                  frame_index >= 0 ? ("#" + std::to_string(frame_index)).c_str() : "",
                  static_cast<long long>(r.frame_w), static_cast<long long>(r.frame_h), t.total(),
                  shown, o.draw_threshold);
      if (!r.detections.empty()) {
        const auto& d = r.detections[0];
        std::printf(" (best %s %.3f at [%.0f, %.0f, %.0f, %.0f])",
                    info.class_names[d.class_id].c_str(), d.score, d.x_min, d.y_min, d.x_max,
                    d.y_max);
      }
      std::printf("\n");
    }
    if (!o.annotate.empty()) {
      cv::Mat bgr = to_display(frame);
      draw(bgr, r, info, o.draw_threshold);
      std::string stem = fs::path(name).stem().string();
      if (frame_index >= 0) stem += "_" + std::to_string(frame_index);
      jfd3::data::write_image_atomic((fs::path(o.annotate) / (stem + ".png")).string(), bgr);
    }
    const auto now = std::chrono::steady_clock::now();
    if (o.quiet && now - last_report > std::chrono::seconds(5)) {
      const double s = std::chrono::duration<double>(now - start).count();
      std::cerr << "jfd3_detect: " << frames << " frames, " << frames / s << " fps\n";
      last_report = now;
    }
  };

  for (const Source& s : sources) {
    if (!s.video) {
      cv::Mat frame;
      try {
        frame = jfd3::data::read_image(s.path);
      } catch (const jfd3::Error& e) {
        std::cerr << e.what() << "\n";
        ++failures;
        continue;
      }
      process(frame, s.image_id, s.path, -1);
      continue;
    }
    cv::VideoCapture cap(s.path);
    if (!cap.isOpened()) {
      std::cerr << s.path << ": cannot open the video\n";
      ++failures;
      continue;
    }
    cv::Mat frame, grey;
    for (int64_t k = 0; cap.read(frame); ++k) {
      if (k % o.video_step) continue;
      // Videos decode to BGR; a grey IR video has equal channels: run it as grey.
      cv::cvtColor(frame, grey, cv::COLOR_BGR2GRAY);
      process(grey, s.image_id + k, s.path, k);
    }
  }
  jfd3::data::write_json_atomic(o.out, results, -1);

  const char* names[8] = {"preprocess", "fdd",     "stem+fsgm",   "backbone",
                          "encoder",    "decoder", "postprocess", "total"};
  std::printf("summary: %lld frames, %lld detections written to %s, %lld unreadable\n",
              static_cast<long long>(frames), static_cast<long long>(kept), o.out.c_str(),
              static_cast<long long>(failures));
  std::printf("latency [ms]   %-12s %8s %8s\n", "stage", "mean", "median");
  for (int i = 0; i < 8; ++i) {
    std::printf("               %-12s %8.2f %8.2f\n", names[i], mean(stage[i]), median(stage[i]));
  }
  return failures == 0 ? 0 : 1;
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  try {
    o = parse(argc, argv);
  } catch (const UsageError& e) {
    std::cerr << "jfd3_detect: " << e.message << "\n" << kUsage;
    return 2;
  }
  try {
    return run(o);
  } catch (const jfd3::Error& e) {
    std::cerr << "jfd3_detect: " << e.what() << "\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "jfd3_detect: " << e.what() << "\n";
    return 1;
  }
}
