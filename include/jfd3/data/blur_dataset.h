// jfd3_blur's pipeline: sharp frames from a source -> blurred copies -> a COCO dataset folder.
//
// Sources:
//   - an image folder (every .png .jpg .jpeg .tif .tiff .bmp .pgm .ppm below it, sorted by path;
//     no boxes: every image is a negative);
//   - a COCO dataset (annotations JSON + image root);
//   - the svanstrom_ir label format: {"categories": [names], "videos": [{"video", "file",
//     "video_class", "distance_bin", "drone_type", "frames": [[[x, y, w, h, cat], ...], ...]}]},
//     one box list per decoded frame (frame i of "frames" = the i-th frame cv::VideoCapture
//     decodes); a frame with an empty list is a negative. Category index c becomes COCO id c + 1.
// Sampling: frame index % step == 0 (per video; per image list for the other sources), then the
// first max_frames of what is left, in source order (videos in label order).
//
// Output folder:
//   sharp/<name>.png             the sharp frame as blurred (mono-converted if asked), lossless
//   blurred/<name>.png           copy 0 (with --copies K > 1: blurred/<name>_b<k>.png)
//   annotations.json             COCO; one image per blurred copy, with the blur attributes
//   summary.json                 counts, level histogram, targets missed, the options
// Every file is written to a temporary name and renamed; annotations.json and summary.json come
// last, so a folder without them is an interrupted run.
#pragma once

#include <cstdint>
#include <iosfwd>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "jfd3/data/blur.h"
#include "jfd3/data/coco.h"

namespace jfd3 {
namespace data {

struct SourceBox {
  double x = 0, y = 0, w = 0, h = 0, area = 0;
  int64_t category_id = 0;
  bool iscrowd = false;
};

struct SharpFrame {
  cv::Mat image;
  std::string name;           // output name without extension; may contain '/'
  nlohmann::json attributes;  // copied into every output image record of this frame
  std::vector<SourceBox> boxes;
};

struct SourceSpec {
  enum class Kind { kImageFolder, kCoco, kVideoLabels };
  Kind kind = Kind::kImageFolder;
  std::string path;                 // the folder, the COCO JSON, or the label JSON
  std::string root;                 // images / videos are relative to it; "" = the JSON's folder
  std::vector<std::string> videos;  // labels: only these videos (by "video" name); empty = all
  int64_t step = 1;
  int64_t max_frames = -1;  // < 0: no limit
  bool mono = false;        // convert 3/4-channel frames to one grey channel
};

class FrameSource {
 public:
  virtual ~FrameSource() = default;
  // The number of frames next() will deliver (known from the listing before decoding).
  virtual size_t planned() const = 0;
  // The next sharp frame, false at the end. Throws jfd3::Error naming the file and the record.
  virtual bool next(SharpFrame& frame) = 0;
  virtual std::vector<CocoCategory> categories() const = 0;
  // What the source noticed on the way (e.g. a video that decodes fewer frames than labelled).
  virtual std::vector<std::string> warnings() const { return {}; }
  // One line saying what is read, for the summary.
  virtual std::string describe() const = 0;
};

// Opens and validates the listing (labels, COCO JSON, folder); frames are decoded by next().
std::unique_ptr<FrameSource> open_frame_source(const SourceSpec& spec);

struct BlurRunOptions {
  std::string out_dir;
  int copies = 1;
  BlurOptions blur;
  int64_t progress_every = 100;  // frames between progress lines; <= 0: none
  std::string command_line;      // recorded in annotations.json "info"
};

// Runs the whole pipeline; progress goes to `progress` (stderr in the tool). Returns the summary
// (also written as summary.json).
nlohmann::json run_blur_dataset(FrameSource& source, const BlurRunOptions& options,
                                std::ostream& progress);

// The summary as a few human lines (level histogram, targets missed, counts, where it went).
std::string format_blur_summary(const nlohmann::json& summary, const std::string& out_dir);

// The options as JSON (recorded with the dataset, so anyone can rebuild the same files).
nlohmann::json to_json(const BlurOptions& options);

}  // namespace data
}  // namespace jfd3
