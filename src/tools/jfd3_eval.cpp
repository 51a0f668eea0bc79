// jfd3_eval: COCO detection metrics (pycocotools' definitions) with breakdowns by image
// attribute, a PR plot, and the signal-to-clutter report. The work lives in
// jfd3/data/eval_report.h; this file parses arguments and prints.
#include <iostream>

#include "jfd3/data/cli.h"
#include "jfd3/data/coco.h"
#include "jfd3/data/eval_report.h"
#include "jfd3/data/json_io.h"
#include "jfd3/data/pr_plot.h"
#include "jfd3/error.h"

namespace {

using namespace jfd3::data;

const char kUsage[] = R"(usage:
  jfd3_eval GT.json DT.json [--by ATTRIBUTE]... [--json OUT.json] [--plot OUT.png]
      COCO bbox metrics of the results DT.json (a list of {image_id, category_id, bbox, score})
      against the ground truth GT.json: AP50 AR50 AP AR first, then AP75 AR1 AR10 and by size,
      for all classes and per class; --by repeats it on the images of each value of an image
      attribute (blur_level, distance_bin, video_class, ...). --plot draws PR curves at IoU .5
      (per value of the first --by, or overall).
  jfd3_eval --scr GT.json [--image-root DIR] [--feature-root DIR] [--margin PX] [--by ATTR]...
            [--json OUT.json]
      mean signal-to-clutter ratio of the GT boxes in the images (file_name, and sharp_file when
      present), by blur_level unless --by is given; --feature-root DIR adds DIR/<name>.npy maps.
  jfd3_eval --gt-as-dt OUT.json GT.json
      writes the ground truth as detections with score 1 (a perfect-detector baseline).
)";

int run(int argc, char** argv) {
  ArgCursor args(argc, argv);
  std::vector<std::string> positional, by;
  std::string json_out, plot_out, image_root, feature_root, gt_as_dt;
  bool scr = false;
  double margin = 20.0;
  while (!args.done()) {
    const std::string a = args.take();
    if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      return 0;
    } else if (a == "--by") {
      by.push_back(args.value(a));
    } else if (a == "--json") {
      json_out = args.value(a);
    } else if (a == "--plot") {
      plot_out = args.value(a);
    } else if (a == "--scr") {
      scr = true;
    } else if (a == "--image-root") {
      image_root = args.value(a);
    } else if (a == "--feature-root") {
      feature_root = args.value(a);
    } else if (a == "--margin") {
      margin = args.number(a);
    } else if (a == "--gt-as-dt") {
      gt_as_dt = args.value(a);
    } else if (!a.empty() && a[0] == '-' && a.size() > 1) {
      throw UsageError{"unknown option '" + a + "'"};
    } else {
      positional.push_back(a);
    }
  }

  if (!gt_as_dt.empty()) {
    if (positional.size() != 1) throw UsageError{"--gt-as-dt OUT.json needs one GT.json"};
    const CocoDataset gt = read_coco_gt(positional[0]);
    const nlohmann::json dt = gt_as_results(gt);
    write_json_atomic(gt_as_dt, dt, -1);
    std::cout << "jfd3_eval: wrote " << dt.size() << " detections (the ground truth, score 1) to "
              << gt_as_dt << "\n";
    return 0;
  }

  if (scr) {
    if (positional.size() != 1) throw UsageError{"--scr needs one GT.json"};
    if (!(margin >= 0)) throw UsageError{"--margin must be >= 0"};
    const CocoDataset gt = read_coco_gt(positional[0]);
    ScrOptions opt;
    opt.image_root = image_root;
    opt.feature_root = feature_root;
    opt.margin = margin;
    opt.by = by;
    const nlohmann::json report = scr_report(gt, opt);
    print_scr_report(std::cout, report);
    if (!json_out.empty()) write_json_atomic(json_out, report);
    return 0;
  }

  if (positional.size() != 2) throw UsageError{"expected GT.json and DT.json"};
  const CocoDataset gt = read_coco_gt(positional[0]);
  size_t dropped = 0;
  const std::vector<CocoAnnotation> dt = read_coco_results(positional[1], gt, &dropped);
  if (dropped) {
    std::cerr << "jfd3_eval: warning: " << positional[1] << ": " << dropped
              << " detections of categories not in " << positional[0]
              << " are ignored (as pycocotools does)\n";
  }
  const EvalReport report = evaluate_report(gt, dt, by);
  std::cout << "jfd3_eval: " << positional[1] << " against " << positional[0] << ": "
            << gt.images.size() << " images, " << dt.size() << " detections\n";
  print_report(std::cout, report);
  // Render before writing anything, so a failure leaves no partial set of outputs.
  cv::Mat plot;
  if (!plot_out.empty()) {
    plot = draw_pr_curves(
        report_curves(report),
        "precision-recall at IoU 0.5" + (by.empty() ? std::string() : " by " + by.front()));
  }
  if (!json_out.empty()) write_json_atomic(json_out, to_json(report));
  if (!plot.empty()) write_image_atomic(plot_out, plot);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const UsageError& e) {
    std::cerr << "jfd3_eval: " << e.message << "\n\n" << kUsage;
    return 2;
  } catch (const jfd3::Error& e) {
    std::cerr << "jfd3_eval: " << e.what() << "\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "jfd3_eval: " << e.what() << "\n";
    return 1;
  }
}
