// libFuzzer target: the label readers of jfd3_blur (jfd3::data::open_frame_source,
// src/core/data/blur_dataset.cpp): the svanstrom_ir video-label JSON ({"categories", "videos":
// [{"video", "file", "frames": [[[x, y, w, h, cat], ...], ...]}]}) and, on the same bytes, the
// COCO source (a COCO ground truth whose images must name files). Only the listing is fuzzed:
// the sources are opened and validated (planned frames, categories, description), no video is
// decoded. The scratch folder holds empty files videos/a.mp4, videos/b.mp4, a.png and b.png so
// that labels naming them get past the "file not found" check.
// Sampling (step, max_frames, the video filter) is taken from the input's size, so the seeds
// stay real label files.
#include <fstream>
#include <memory>
#include <string>

#include "fuzz_common.h"
#include "jfd3/data/blur_dataset.h"
#include "jfd3/error.h"

namespace {

void make_media_files() {
  static const bool done = [] {
    const std::string& dir = jfd3_fuzz::scratch_dir();
    std::filesystem::create_directories(dir + "/videos");
    for (const char* name : {"videos/a.mp4", "videos/b.mp4", "a.png", "b.png"}) {
      std::ofstream(dir + "/" + name).put('\0');
    }
    return true;
  }();
  (void)done;
}

void open_and_list(const jfd3::data::SourceSpec& spec) {
  try {
    std::unique_ptr<jfd3::data::FrameSource> source = jfd3::data::open_frame_source(spec);
    const size_t planned = source->planned();
    // The label source refuses a listing that selects no frame ("no frames selected").
    if (spec.kind == jfd3::data::SourceSpec::Kind::kVideoLabels) FUZZ_CHECK(planned > 0);
    if (spec.max_frames >= 0) FUZZ_CHECK(planned <= static_cast<size_t>(spec.max_frames));
    for (const jfd3::data::CocoCategory& c : source->categories()) (void)c.name.size();
    (void)source->describe();
    (void)source->warnings();
  } catch (const jfd3::Error&) {
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  make_media_files();
  const std::string path = jfd3_fuzz::write_scratch("labels.json", data, size);
  jfd3::data::SourceSpec spec;
  spec.path = path;
  spec.step = 1 + static_cast<int64_t>(size % 3);
  spec.max_frames = size % 5 == 0 ? 2 : -1;
  if (size % 7 == 0) spec.videos = {"a"};
  spec.kind = jfd3::data::SourceSpec::Kind::kVideoLabels;
  open_and_list(spec);
  spec.kind = jfd3::data::SourceSpec::Kind::kCoco;
  spec.videos.clear();
  open_and_list(spec);
  return 0;
}
