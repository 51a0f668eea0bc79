#include "jfd3/data/blur_dataset.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <ostream>
#include <sstream>

#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "jfd3/data/json_io.h"
#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

std::string without_extension(const std::string& path) {
  fs::path p(path);
  return (p.parent_path() / p.stem()).generic_string();
}

// Indices 0, step, 2*step, ... of a list of n, cut to max_frames in total by `budget`.
std::vector<size_t> sample(size_t n, int64_t step, int64_t* budget) {
  std::vector<size_t> out;
  for (size_t i = 0; i < n; i += static_cast<size_t>(step)) {
    if (*budget == 0) break;
    out.push_back(i);
    if (*budget > 0) --*budget;
  }
  return out;
}

// Grey conversion for --mono (3 or 4 channels -> 1, OpenCV's BGR weights); others unchanged.
cv::Mat maybe_mono(const cv::Mat& image, bool mono) {
  if (!mono || (image.channels() != 3 && image.channels() != 4)) return image;
  cv::Mat grey;
  cv::cvtColor(image, grey, image.channels() == 3 ? cv::COLOR_BGR2GRAY : cv::COLOR_BGRA2GRAY);
  return grey;
}

void check_spec(const SourceSpec& spec) {
  if (spec.step < 1) throw Error("source", "step must be >= 1");
  if (spec.path.empty()) throw Error("source", "no input given");
}

// --- image folder -------------------------------------------------------------------------------

class ImageFolderSource : public FrameSource {
 public:
  explicit ImageFolderSource(const SourceSpec& spec) : spec_(spec) {
    std::error_code ec;
    if (!fs::is_directory(spec.path, ec)) throw Error(spec.path, "not a folder");
    static const char* const kExt[] = {".png",  ".jpg", ".jpeg", ".tif",
                                       ".tiff", ".bmp", ".pgm",  ".ppm"};
    std::vector<std::string> all;
    for (const auto& entry : fs::recursive_directory_iterator(spec.path)) {
      if (!entry.is_regular_file()) continue;
      const std::string ext = lower(entry.path().extension().string());
      if (std::find(std::begin(kExt), std::end(kExt), ext) == std::end(kExt)) continue;
      all.push_back(fs::relative(entry.path(), spec.path).generic_string());
    }
    std::sort(all.begin(), all.end());
    int64_t budget = spec.max_frames;
    for (size_t i : sample(all.size(), spec.step, &budget)) files_.push_back(all[i]);
    if (files_.empty()) throw Error(spec.path, "no image files (png, jpg, tif, bmp, pgm) found");
  }
  size_t planned() const override { return files_.size(); }
  bool next(SharpFrame& f) override {
    if (pos_ >= files_.size()) return false;
    const std::string& rel = files_[pos_++];
    f.image = maybe_mono(read_image(join_path(spec_.path, rel)), spec_.mono);
    f.name = without_extension(rel);
    f.attributes = {{"source_file", rel}};
    f.boxes.clear();
    return true;
  }
  std::vector<CocoCategory> categories() const override { return {}; }
  std::string describe() const override {
    return "image folder " + spec_.path + " (" + std::to_string(files_.size()) + " images)";
  }

 private:
  SourceSpec spec_;
  std::vector<std::string> files_;
  size_t pos_ = 0;
};

// --- COCO dataset --------------------------------------------------------------------------------

class CocoSource : public FrameSource {
 public:
  explicit CocoSource(const SourceSpec& spec) : spec_(spec), gt_(read_coco_gt(spec.path)) {
    root_ = spec.root.empty() ? parent_folder(spec.path) : spec.root;
    int64_t budget = spec.max_frames;
    chosen_ = sample(gt_.images.size(), spec.step, &budget);
    for (const CocoAnnotation& a : gt_.annotations) boxes_[a.image_id].push_back(a);
    for (size_t i : chosen_) {
      const CocoImage& im = gt_.images[i];
      if (im.file_name.empty()) {
        throw Error(spec.path, "images record " + std::to_string(i) + " (id " +
                                   std::to_string(im.id) + "): no file_name");
      }
    }
  }
  size_t planned() const override { return chosen_.size(); }
  bool next(SharpFrame& f) override {
    if (pos_ >= chosen_.size()) return false;
    const size_t i = chosen_[pos_++];
    const CocoImage& im = gt_.images[i];
    const std::string where =
        spec_.path + ": images record " + std::to_string(i) + " (id " + std::to_string(im.id) + ")";
    try {
      f.image = maybe_mono(read_image(join_path(root_, im.file_name)), spec_.mono);
    } catch (const Error& e) {
      throw Error(where, e.what());
    }
    if ((im.width > 0 && im.width != f.image.cols) ||
        (im.height > 0 && im.height != f.image.rows)) {
      throw Error(where, "image is " + std::to_string(f.image.cols) + "x" +
                             std::to_string(f.image.rows) + " but the record says " +
                             std::to_string(im.width) + "x" + std::to_string(im.height));
    }
    f.name = without_extension(im.file_name);
    f.attributes = json::object();
    for (auto it = im.record.begin(); it != im.record.end(); ++it) {
      if (it.key() == "id" || it.key() == "file_name" || it.key() == "width" ||
          it.key() == "height") {
        continue;
      }
      f.attributes[it.key()] = it.value();
    }
    f.attributes["source_file"] = im.file_name;
    f.attributes["source_image_id"] = im.id;
    f.boxes.clear();
    auto it = boxes_.find(im.id);
    if (it != boxes_.end()) {
      for (const CocoAnnotation& a : it->second) {
        f.boxes.push_back({a.x, a.y, a.w, a.h, a.area, a.category_id, a.iscrowd});
      }
    }
    return true;
  }
  std::vector<CocoCategory> categories() const override { return gt_.categories; }
  std::string describe() const override {
    return "COCO " + spec_.path + " (" + std::to_string(chosen_.size()) + " of " +
           std::to_string(gt_.images.size()) + " images)";
  }

 private:
  SourceSpec spec_;
  CocoDataset gt_;
  std::string root_;
  std::vector<size_t> chosen_;
  std::map<int64_t, std::vector<CocoAnnotation>> boxes_;
  size_t pos_ = 0;
};

// --- svanstrom_ir videos + labels ----------------------------------------------------------------

class VideoLabelSource : public FrameSource {
 public:
  explicit VideoLabelSource(const SourceSpec& spec) : spec_(spec) {
    const json doc = read_json_file(spec.path);
    root_ = spec.root.empty() ? parent_folder(spec.path) : spec.root;
    if (!doc.is_object() || !doc.contains("videos") || !doc["videos"].is_array()) {
      throw Error(spec.path, "expected an object with a \"videos\" array (svanstrom_ir labels)");
    }
    if (!doc.contains("categories") || !doc["categories"].is_array()) {
      throw Error(spec.path, "expected a \"categories\" array of class names");
    }
    const json& cats = doc["categories"];
    for (size_t c = 0; c < cats.size(); ++c) {
      const json& n = cats[c].is_object() && cats[c].contains("name") ? cats[c]["name"] : cats[c];
      if (!n.is_string()) {
        throw Error(spec.path, "categories record " + std::to_string(c) + ": not a name");
      }
      categories_.push_back({static_cast<int64_t>(c) + 1, n.get<std::string>(), ""});
    }

    const json& videos = doc["videos"];
    std::vector<bool> wanted_found(spec.videos.size(), false);
    int64_t budget = spec.max_frames;
    for (size_t v = 0; v < videos.size(); ++v) {
      const json& r = videos[v];
      Video video;
      std::string where = "videos record " + std::to_string(v);
      if (!r.is_object() || !r.contains("video") || !r["video"].is_string() ||
          !r.contains("file") || !r["file"].is_string() || !r.contains("frames") ||
          !r["frames"].is_array()) {
        throw Error(spec.path, where + ": needs \"video\", \"file\" and a \"frames\" array");
      }
      video.name = r["video"].get<std::string>();
      where += " (" + video.name + ")";
      if (!spec.videos.empty()) {
        auto it = std::find(spec.videos.begin(), spec.videos.end(), video.name);
        if (it == spec.videos.end()) continue;
        wanted_found[it - spec.videos.begin()] = true;
      }
      video.file = r["file"].get<std::string>();
      video.attributes = json::object();
      for (auto it = r.begin(); it != r.end(); ++it) {
        static const char* const kSkip[] = {"frames", "file", "width", "height", "num_frames"};
        if (std::find(std::begin(kSkip), std::end(kSkip), it.key()) != std::end(kSkip)) continue;
        video.attributes[it.key()] = it.value();
      }
      video.attributes["source_file"] = video.file;
      const json& frames = r["frames"];
      video.boxes.resize(frames.size());
      for (size_t f = 0; f < frames.size(); ++f) {
        if (!frames[f].is_array()) {
          throw Error(spec.path, where + " frame " + std::to_string(f) + ": not a box list");
        }
        for (size_t b = 0; b < frames[f].size(); ++b) {
          const json& box = frames[f][b];
          const std::string at =
              where + " frame " + std::to_string(f) + " box " + std::to_string(b) + ": ";
          if (!box.is_array() || box.size() != 5) {
            throw Error(spec.path,
                        at + "expected [x, y, w, h, category] (found " + box.dump() + ")");
          }
          SourceBox sb;
          try {
            sb.x = json_number(box[0], "bbox x");
            sb.y = json_number(box[1], "bbox y");
            sb.w = json_number(box[2], "bbox width");
            sb.h = json_number(box[3], "bbox height");
            const int64_t c = json_integer(box[4], "category");
            if (c < 0 || c >= static_cast<int64_t>(categories_.size())) {
              throw Error(
                  "", "category " + std::to_string(c) + " is not an index of " + "\"categories\"");
            }
            sb.category_id = c + 1;
          } catch (const Error& e) {
            throw Error(spec.path, at + e.what());
          }
          if (sb.w < 0 || sb.h < 0) throw Error(spec.path, at + "bbox width/height is negative");
          sb.area = sb.w * sb.h;
          video.boxes[f].push_back(sb);
        }
      }
      video.index = v;
      video.frames = sample(frames.size(), spec.step, &budget);
      if (video.frames.empty()) continue;
      const std::string file = join_path(root_, video.file);
      std::error_code ec;
      if (!fs::is_regular_file(file, ec)) {
        throw Error(spec.path, where + ": video file " + file + " not found");
      }
      planned_ += video.frames.size();
      videos_.push_back(std::move(video));
    }
    for (size_t i = 0; i < spec.videos.size(); ++i) {
      if (!wanted_found[i]) throw Error(spec.path, "no video named \"" + spec.videos[i] + "\"");
    }
    if (planned_ == 0) throw Error(spec.path, "no frames selected");
  }

  size_t planned() const override { return planned_; }

  bool next(SharpFrame& out) override {
    while (v_ < videos_.size()) {
      Video& video = videos_[v_];
      if (f_ >= video.frames.size()) {
        ++v_, f_ = 0, capture_.release();
        continue;
      }
      const std::string file = join_path(root_, video.file);
      const std::string where =
          spec_.path + ": videos record " + std::to_string(video.index) + " (" + video.name + ")";
      if (f_ == 0 && !capture_.isOpened()) {
        if (!capture_.open(file)) throw Error(where, "cannot open video " + file);
        decoded_ = 0;
      }
      const size_t want = video.frames[f_];
      cv::Mat frame;
      bool ok = true;
      while (ok && decoded_ < want) ok = capture_.grab(), decoded_ += ok ? 1 : 0;
      if (ok) ok = capture_.read(frame) && !frame.empty();
      if (!ok) {
        warnings_.push_back(video.name + ": " + file + " decodes " + std::to_string(decoded_) +
                            " frames, the labels have " + std::to_string(video.boxes.size()) +
                            "; " + std::to_string(video.frames.size() - f_) +
                            " sampled frames skipped");
        planned_ -= video.frames.size() - f_;
        f_ = video.frames.size();
        continue;
      }
      ++decoded_;
      ++f_;
      char name[32];
      std::snprintf(name, sizeof name, "_%06zu", want);
      out.image = maybe_mono(frame, spec_.mono);
      out.name = video.name + name;
      out.attributes = video.attributes;
      out.attributes["frame_index"] = want;
      out.boxes = video.boxes[want];
      return true;
    }
    return false;
  }

  std::vector<CocoCategory> categories() const override { return categories_; }
  std::vector<std::string> warnings() const override { return warnings_; }
  std::string describe() const override {
    return "video labels " + spec_.path + " (" + std::to_string(videos_.size()) + " videos, " +
           "every " + std::to_string(spec_.step) + " frames)";
  }

 private:
  struct Video {
    size_t index = 0;
    std::string name, file;
    json attributes;
    std::vector<std::vector<SourceBox>> boxes;  // per decoded frame
    std::vector<size_t> frames;                 // sampled frame indices
  };
  SourceSpec spec_;
  std::string root_;
  std::vector<CocoCategory> categories_;
  std::vector<Video> videos_;
  std::vector<std::string> warnings_;
  size_t planned_ = 0;
  size_t v_ = 0, f_ = 0, decoded_ = 0;
  cv::VideoCapture capture_;
};

std::string duration_text(double seconds) {
  char buf[32];
  const long s = static_cast<long>(seconds + 0.5);
  if (s >= 3600) {
    std::snprintf(buf, sizeof buf, "%ldh%02ldm", s / 3600, (s / 60) % 60);
  } else if (s >= 60) {
    std::snprintf(buf, sizeof buf, "%ldm%02lds", s / 60, s % 60);
  } else {
    std::snprintf(buf, sizeof buf, "%lds", s);
  }
  return buf;
}

const char* targeting_name(LevelTargeting t) {
  switch (t) {
    case LevelTargeting::kNone:
      return "none";
    case LevelTargeting::kBalanced:
      return "balanced";
    case LevelTargeting::kMix:
      return "mix";
    case LevelTargeting::kFixed:
      return "fixed";
  }
  return "?";
}

struct Stats {
  double min = 0, max = 0, sum = 0;
  size_t n = 0;
  void add(double v) {
    if (!std::isfinite(v)) return;
    min = n ? std::min(min, v) : v;
    max = n ? std::max(max, v) : v;
    sum += v;
    ++n;
  }
  json to_json() const {
    if (!n) return json{{"n", 0}};
    return {{"n", n}, {"min", min}, {"mean", sum / static_cast<double>(n)}, {"max", max}};
  }
};

const BlurLevel kAllLevels[] = {BlurLevel::kSevere, BlurLevel::kModerate, BlurLevel::kMild,
                                BlurLevel::kExtreme, BlurLevel::kNegligible};

}  // namespace

std::unique_ptr<FrameSource> open_frame_source(const SourceSpec& spec) {
  check_spec(spec);
  switch (spec.kind) {
    case SourceSpec::Kind::kImageFolder:
      return std::make_unique<ImageFolderSource>(spec);
    case SourceSpec::Kind::kCoco:
      return std::make_unique<CocoSource>(spec);
    case SourceSpec::Kind::kVideoLabels:
      return std::make_unique<VideoLabelSource>(spec);
  }
  throw Error("source", "unknown kind");
}

json to_json(const BlurOptions& o) {
  json j = {{"seed", o.seed},
            {"length_min", o.length_min},
            {"length_max", o.length_max},
            {"length_distribution",
             o.length_distribution == LengthDistribution::kUniform ? "uniform" : "log-uniform"},
            {"angle_min_deg", o.angle_min},
            {"angle_max_deg", o.angle_max},
            {"noise_sigma", o.noise_sigma},
            {"border", o.border == cv::BORDER_REPLICATE ? "replicate" : "reflect"},
            {"psnr_peak", o.peak > 0 ? json(o.peak) : json("depth max")},
            {"targeting", targeting_name(o.targeting)},
            {"kernel", "area coverage of a length x 1 px rectangle, normalised"}};
  if (o.targeting == LevelTargeting::kMix) j["mix"] = {o.mix[0], o.mix[1], o.mix[2]};
  if (o.targeting == LevelTargeting::kFixed) j["level"] = blur_level_name(o.fixed_level);
  if (o.targeting != LevelTargeting::kNone) {
    j["psnr_tolerance"] = o.psnr_tolerance;
    j["max_search_steps"] = o.max_search_steps;
  }
  return j;
}

json run_blur_dataset(FrameSource& source, const BlurRunOptions& opt, std::ostream& progress) {
  if (opt.out_dir.empty()) throw Error("jfd3_blur", "no output folder given");
  if (opt.copies < 1) throw Error("jfd3_blur", "copies must be >= 1");
  const auto start = std::chrono::steady_clock::now();
  auto elapsed = [&]() {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  };
  const std::vector<CocoCategory> categories = source.categories();
  std::map<int64_t, bool> known_category;
  for (const CocoCategory& c : categories) known_category[c.id] = true;

  json images = json::array(), annotations = json::array();
  std::map<std::string, size_t> level_count, target_count, missed_by_target;
  std::map<std::string, Stats> psnr_by_level;
  Stats length_stats;
  std::vector<std::string> missed_examples;
  size_t frames = 0, negative_frames = 0, missed = 0;
  int64_t image_id = 0, annotation_id = 0;
  SharpFrame frame;
  while (source.next(frame)) {
    const cv::Mat& sharp = frame.image;
    const std::string sharp_file = "sharp/" + frame.name + ".png";
    write_image_atomic(join_path(opt.out_dir, sharp_file), sharp);
    if (frame.boxes.empty()) ++negative_frames;
    for (int copy = 0; copy < opt.copies; ++copy) {
      const uint64_t item = static_cast<uint64_t>(frames) * opt.copies + copy;
      BlurResult r;
      try {
        r = synthesize_blur(sharp, opt.blur, item);
      } catch (const Error& e) {
        throw Error(frame.name, e.what());
      }
      const std::string file =
          "blurred/" + frame.name + (opt.copies > 1 ? "_b" + std::to_string(copy) : "") + ".png";
      write_image_atomic(join_path(opt.out_dir, file), r.blurred);

      json rec = frame.attributes.is_object() ? frame.attributes : json::object();
      rec["id"] = ++image_id;
      rec["file_name"] = file;
      rec["width"] = sharp.cols;
      rec["height"] = sharp.rows;
      rec["sharp_file"] = sharp_file;
      rec["copy"] = copy;
      rec["blur_level"] = blur_level_name(r.level);
      rec["psnr"] = std::isfinite(r.psnr) ? json(r.psnr) : json(nullptr);
      rec["kernel"] = {{"length", r.length},
                       {"angle_deg", r.angle_deg},
                       {"width", r.kernel_width},
                       {"height", r.kernel_height}};
      rec["noise_sigma"] = opt.blur.noise_sigma;
      if (r.targeted) {
        rec["target_level"] = blur_level_name(r.target_level);
        rec["target_psnr"] = r.target_psnr;
        rec["target_reached"] = r.target_reached;
        ++target_count[blur_level_name(r.target_level)];
        if (!r.target_reached) {
          ++missed;
          ++missed_by_target[blur_level_name(r.target_level)];
          if (missed_examples.size() < 20) missed_examples.push_back(file);
        }
      }
      images.push_back(std::move(rec));
      ++level_count[blur_level_name(r.level)];
      psnr_by_level[blur_level_name(r.level)].add(r.psnr);
      length_stats.add(r.length);

      for (const SourceBox& b : frame.boxes) {
        if (!categories.empty() && !known_category.count(b.category_id)) {
          throw Error(frame.name, "box category " + std::to_string(b.category_id) +
                                      " is not a category of the source");
        }
        annotations.push_back({{"id", ++annotation_id},
                               {"image_id", image_id},
                               {"category_id", b.category_id},
                               {"bbox", {b.x, b.y, b.w, b.h}},
                               {"area", b.area},
                               {"iscrowd", b.iscrowd ? 1 : 0}});
      }
    }
    ++frames;
    if (opt.progress_every > 0 && frames % static_cast<size_t>(opt.progress_every) == 0) {
      const double t = elapsed(), rate = frames / std::max(t, 1e-9);
      const size_t planned = std::max(source.planned(), frames);
      char line[160];
      std::snprintf(line, sizeof line,
                    "[jfd3_blur] %zu/%zu frames (%zu images), %.1f frames/s, "
                    "ETA %s\n",
                    frames, planned, static_cast<size_t>(image_id), rate,
                    duration_text((planned - frames) / rate).c_str());
      progress << line << std::flush;
    }
  }
  if (frames == 0) throw Error("jfd3_blur", "the source delivered no frames");

  json cats = json::array();
  for (const CocoCategory& c : categories) {
    json r = {{"id", c.id}, {"name", c.name}};
    if (!c.supercategory.empty()) r["supercategory"] = c.supercategory;
    cats.push_back(std::move(r));
  }
  json doc = {{"info",
               {{"description", "motion-blurred / sharp pairs made by jfd3_blur"},
                {"source", source.describe()},
                {"copies", opt.copies},
                {"options", to_json(opt.blur)},
                {"command", opt.command_line},
                {"blur_levels_db",
                 {{"severe", {10, 20}}, {"moderate", {20, 22.5}}, {"mild", {22.5, 32}}}}}},
              {"images", std::move(images)},
              {"annotations", std::move(annotations)},
              {"categories", std::move(cats)}};

  json levels = json::object(), psnr = json::object();
  for (BlurLevel l : kAllLevels) {
    const std::string n = blur_level_name(l);
    levels[n] = level_count[n];
    if (level_count[n]) psnr[n] = psnr_by_level[n].to_json();
  }
  json summary = {{"source", source.describe()},
                  {"frames", frames},
                  {"images", image_id},
                  {"annotations", annotation_id},
                  {"negative_frames", negative_frames},
                  {"levels", levels},
                  {"psnr_by_level", psnr},
                  {"kernel_length", length_stats.to_json()},
                  {"options", to_json(opt.blur)},
                  {"copies", opt.copies},
                  {"warnings", source.warnings()},
                  {"elapsed_s", elapsed()}};
  if (opt.blur.targeting != LevelTargeting::kNone) {
    json targets = json::object(), missed_j = json::object();
    for (BlurLevel l : {BlurLevel::kSevere, BlurLevel::kModerate, BlurLevel::kMild}) {
      const std::string n = blur_level_name(l);
      targets[n] = target_count[n];
      missed_j[n] = missed_by_target[n];
    }
    summary["targets"] = targets;
    summary["targets_missed"] = missed_j;
    summary["targets_missed_total"] = missed;
    summary["targets_missed_examples"] = missed_examples;
  }
  write_json_atomic(join_path(opt.out_dir, "annotations.json"), doc);
  write_json_atomic(join_path(opt.out_dir, "summary.json"), summary);
  return summary;
}

std::string format_blur_summary(const json& s, const std::string& out_dir) {
  std::ostringstream o;
  o << "jfd3_blur: " << s.value("frames", 0) << " sharp frames -> " << s.value("images", 0)
    << " blurred images, " << s.value("annotations", 0) << " boxes ("
    << s.value("negative_frames", 0) << " frames without boxes) in " << out_dir << "\n";
  o << "  blur levels (PSNR dB):";
  const json& levels = s["levels"];
  for (BlurLevel l : kAllLevels) {
    const std::string n = blur_level_name(l);
    const size_t c = levels.value(n, size_t{0});
    if (c == 0 && (l == BlurLevel::kExtreme || l == BlurLevel::kNegligible)) continue;
    o << "  " << n << " " << c;
  }
  o << "\n";
  if (s.contains("targets")) {
    o << "  targets:";
    for (auto it = s["targets"].begin(); it != s["targets"].end(); ++it) {
      o << "  " << it.key() << " " << it.value().get<size_t>() << " (missed "
        << s["targets_missed"].value(it.key(), size_t{0}) << ")";
    }
    o << "\n";
    if (s.value("targets_missed_total", size_t{0}) > 0) {
      o << "  " << s["targets_missed_total"].get<size_t>()
        << " images could not reach their target level (frame too flat for length_max, or "
           "too noisy); their blur_level records what was made (see summary.json)\n";
    }
  }
  for (const json& w : s["warnings"]) o << "  warning: " << w.get<std::string>() << "\n";
  char t[64];
  std::snprintf(t, sizeof t, "  %.1f s\n", s.value("elapsed_s", 0.0));
  o << t;
  return o.str();
}

}  // namespace data
}  // namespace jfd3
