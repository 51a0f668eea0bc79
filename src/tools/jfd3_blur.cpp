// jfd3_blur: makes motion-blurred / sharp image pairs with COCO labels from sharp frames.
// The pipeline lives in jfd3/data/blur_dataset.h; this file parses arguments and prints.
#include <iostream>

#include <opencv2/core.hpp>

#include "jfd3/data/blur_dataset.h"
#include "jfd3/data/cli.h"
#include "jfd3/error.h"

namespace {

using namespace jfd3::data;

const char kUsage[] = R"(usage: jfd3_blur --out DIR SOURCE [options]

Source (exactly one):
  --images DIR          every image file below DIR, sorted by path (no boxes)
  --coco FILE.json      a COCO dataset; images under --image-root (default: the JSON's folder)
  --split LABELS.json   svanstrom_ir videos + labels (train.json, val.json); videos under
                        --video-root (default: the JSON's folder)
  --image-root DIR, --video-root DIR
  --videos A,B,...|@FILE  only these videos (by "video" name)
  --step N              every N-th frame: frame index % N == 0, per video (default 1)
  --max-frames N        at most N sharp frames in all (default: no limit)
  --mono                convert 3/4-channel frames to one grey channel

Blur:
  --copies K            blurred copies per sharp frame (default 1)
  --seed S              random seed (default 0); item i = frame * K + copy draws from (S, i)
  --levels MODE         balanced (default): target levels severe/moderate/mild, a random
                        permutation per 3 items; mix:S,M,L: target drawn with these weights;
                        severe|moderate|mild: one level; none: no target, length drawn at random
  --length-min L        kernel length range in px (default 1 .. 64); with a target, the
  --length-max L        range the length search may use
  --length-dist D       uniform (default) | log (log-uniform), for --levels none
  --angle-min A         motion direction range in degrees (default 0 .. 180)
  --angle-max A
  --noise-sigma S       Gaussian sensor noise, std. dev. in the image's units (default 0)
  --border B            reflect (default, BORDER_REFLECT_101) | replicate
  --psnr-peak P         PSNR peak value (default: 255 for 8-bit, 65535 for 16-bit)
  --psnr-tolerance DB   length search stops this close to the target PSNR (default 0.05)
  --max-search-steps N  blur evaluations per image at most (default 24)

Output:
  --out DIR             DIR/sharp/*.png, DIR/blurred/*.png, DIR/annotations.json, DIR/summary.json
  --progress N          a progress line on stderr every N frames (default 100, 0 = none)
)";

void parse_levels(const std::string& v, BlurOptions& o) {
  if (v == "balanced") {
    o.targeting = LevelTargeting::kBalanced;
  } else if (v == "none") {
    o.targeting = LevelTargeting::kNone;
  } else if (v.rfind("mix:", 0) == 0) {
    const std::vector<std::string> w = split_list(v.substr(4), "--levels");
    if (w.size() != 3) throw UsageError{"--levels mix:S,M,L needs three weights"};
    o.targeting = LevelTargeting::kMix;
    try {
      for (int i = 0; i < 3; ++i) o.mix[i] = std::stod(w[i]);
    } catch (const std::exception&) {
      throw UsageError{"--levels mix:S,M,L: weights must be numbers"};
    }
  } else {
    try {
      o.fixed_level = blur_level_from_name(v);
      o.targeting = LevelTargeting::kFixed;
    } catch (const jfd3::Error&) {
      throw UsageError{"--levels: expected balanced, none, mix:S,M,L, severe, moderate or mild"};
    }
  }
}

int run(int argc, char** argv) {
  ArgCursor args(argc, argv);
  SourceSpec spec;
  BlurRunOptions run;
  run.blur.targeting = LevelTargeting::kBalanced;
  int sources = 0;
  while (!args.done()) {
    const std::string a = args.take();
    if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      return 0;
    } else if (a == "--images") {
      spec.kind = SourceSpec::Kind::kImageFolder, spec.path = args.value(a), ++sources;
    } else if (a == "--coco") {
      spec.kind = SourceSpec::Kind::kCoco, spec.path = args.value(a), ++sources;
    } else if (a == "--split") {
      spec.kind = SourceSpec::Kind::kVideoLabels, spec.path = args.value(a), ++sources;
    } else if (a == "--image-root" || a == "--video-root") {
      spec.root = args.value(a);
    } else if (a == "--videos") {
      spec.videos = split_list(args.value(a), a);
    } else if (a == "--step") {
      spec.step = args.integer(a);
    } else if (a == "--max-frames") {
      spec.max_frames = args.integer(a);
    } else if (a == "--mono") {
      spec.mono = true;
    } else if (a == "--copies") {
      run.copies = static_cast<int>(args.integer(a));
    } else if (a == "--seed") {
      run.blur.seed = static_cast<uint64_t>(args.integer(a));
    } else if (a == "--levels") {
      parse_levels(args.value(a), run.blur);
    } else if (a == "--length-min") {
      run.blur.length_min = args.number(a);
    } else if (a == "--length-max") {
      run.blur.length_max = args.number(a);
    } else if (a == "--length-dist") {
      const std::string v = args.value(a);
      if (v != "uniform" && v != "log") throw UsageError{"--length-dist: uniform or log"};
      run.blur.length_distribution =
          v == "log" ? LengthDistribution::kLogUniform : LengthDistribution::kUniform;
    } else if (a == "--angle-min") {
      run.blur.angle_min = args.number(a);
    } else if (a == "--angle-max") {
      run.blur.angle_max = args.number(a);
    } else if (a == "--noise-sigma") {
      run.blur.noise_sigma = args.number(a);
    } else if (a == "--border") {
      const std::string v = args.value(a);
      if (v != "reflect" && v != "replicate") throw UsageError{"--border: reflect or replicate"};
      run.blur.border = v == "reflect" ? cv::BORDER_REFLECT_101 : cv::BORDER_REPLICATE;
    } else if (a == "--psnr-peak") {
      run.blur.peak = args.number(a);
    } else if (a == "--psnr-tolerance") {
      run.blur.psnr_tolerance = args.number(a);
    } else if (a == "--max-search-steps") {
      run.blur.max_search_steps = static_cast<int>(args.integer(a));
    } else if (a == "--out") {
      run.out_dir = args.value(a);
    } else if (a == "--progress") {
      run.progress_every = args.integer(a);
    } else {
      throw UsageError{"unknown argument '" + a + "'"};
    }
  }
  if (sources != 1) throw UsageError{"give exactly one of --images, --coco, --split"};
  if (run.out_dir.empty()) throw UsageError{"--out DIR is required"};
  run.command_line = args.command_line("jfd3_blur");

  std::unique_ptr<FrameSource> source = open_frame_source(spec);
  std::cerr << "[jfd3_blur] " << source->describe() << ": " << source->planned() << " frames x "
            << run.copies << " copies -> " << run.out_dir << "\n";
  const nlohmann::json summary = run_blur_dataset(*source, run, std::cerr);
  std::cout << format_blur_summary(summary, run.out_dir);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const UsageError& e) {
    std::cerr << "jfd3_blur: " << e.message << "\n\n" << kUsage;
    return 2;
  } catch (const jfd3::Error& e) {
    std::cerr << "jfd3_blur: " << e.what() << "\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "jfd3_blur: " << e.what() << "\n";
    return 1;
  }
}
