// A precision-recall chart drawn with OpenCV: axes with ticks every 0.1, grid, one coloured
// polyline per curve and a legend. Curves are pycocotools' interpolated precision at the 101
// recall thresholds; points where the precision is undefined (-1) are not drawn.
#pragma once

#include <string>
#include <vector>

#include <opencv2/core.hpp>

namespace jfd3 {
namespace data {

struct PrCurve {
  std::string label;              // legend text, e.g. "severe  AP50 0.412"
  std::vector<double> recall;     // x, in [0, 1]
  std::vector<double> precision;  // y, in [0, 1]; < 0 = undefined
};

// An 8-bit BGR image of the curves.
cv::Mat draw_pr_curves(const std::vector<PrCurve>& curves, const std::string& title,
                       int width = 900, int height = 700);

}  // namespace data
}  // namespace jfd3
