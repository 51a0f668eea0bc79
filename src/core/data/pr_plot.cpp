#include "jfd3/data/pr_plot.h"

#include <algorithm>
#include <cstdio>

#include <opencv2/imgproc.hpp>

#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace {

// Distinct colours (BGR) in the order the legend lists them; overall first, in black.
const cv::Scalar kColours[] = {{0, 0, 0},     {40, 40, 220},  {30, 150, 30}, {220, 110, 20},
                               {0, 160, 230}, {160, 40, 160}, {120, 120, 0}, {90, 90, 160},
                               {0, 200, 120}, {200, 0, 120}};

}  // namespace

cv::Mat draw_pr_curves(const std::vector<PrCurve>& curves, const std::string& title, int width,
                       int height) {
  if (width < 300 || height < 250) throw Error("draw_pr_curves", "plot is too small");
  cv::Mat img(height, width, CV_8UC3, cv::Scalar(255, 255, 255));
  const int left = 80, right = 30, top = 50, bottom = 70;
  const int pw = width - left - right, ph = height - top - bottom;
  auto to_px = [&](double r, double p) {
    return cv::Point(left + static_cast<int>(r * pw + 0.5),
                     top + ph - static_cast<int>(p * ph + 0.5));
  };
  const int font = cv::FONT_HERSHEY_SIMPLEX;
  const cv::Scalar grid(225, 225, 225), axis(0, 0, 0);

  for (int i = 0; i <= 10; ++i) {
    const double v = i / 10.0;
    char label[8];
    std::snprintf(label, sizeof label, "%.1f", v);
    cv::line(img, to_px(v, 0), to_px(v, 1), grid, 1);
    cv::line(img, to_px(0, v), to_px(1, v), grid, 1);
    cv::line(img, to_px(v, 0), to_px(v, 0) + cv::Point(0, 6), axis, 1);  // x tick
    cv::line(img, to_px(0, v), to_px(0, v) - cv::Point(6, 0), axis, 1);  // y tick
    int base = 0;
    const cv::Size ts = cv::getTextSize(label, font, 0.45, 1, &base);
    cv::putText(img, label, to_px(v, 0) + cv::Point(-ts.width / 2, 22), font, 0.45, axis, 1,
                cv::LINE_AA);
    cv::putText(img, label, to_px(0, v) + cv::Point(-ts.width - 10, ts.height / 2), font, 0.45,
                axis, 1, cv::LINE_AA);
  }
  cv::rectangle(img, to_px(0, 1), to_px(1, 0), axis, 1);
  cv::putText(img, "recall", cv::Point(left + pw / 2 - 25, height - 20), font, 0.6, axis, 1,
              cv::LINE_AA);
  // The y label, written horizontally above the axis (OpenCV has no rotated text).
  cv::putText(img, "precision", cv::Point(8, top - 12), font, 0.6, axis, 1, cv::LINE_AA);
  cv::putText(img, title, cv::Point(left + 90, top - 18), font, 0.6, axis, 1, cv::LINE_AA);

  const size_t n_colours = sizeof kColours / sizeof kColours[0];
  for (size_t c = 0; c < curves.size(); ++c) {
    const PrCurve& curve = curves[c];
    const cv::Scalar colour = kColours[c % n_colours];
    std::vector<cv::Point> run;
    auto flush = [&]() {
      if (run.size() >= 2) cv::polylines(img, run, false, colour, 2, cv::LINE_AA);
      if (run.size() == 1) cv::circle(img, run[0], 2, colour, -1, cv::LINE_AA);
      run.clear();
    };
    const size_t n = std::min(curve.recall.size(), curve.precision.size());
    for (size_t i = 0; i < n; ++i) {
      if (curve.precision[i] < 0) {
        flush();
        continue;
      }
      run.push_back(
          to_px(std::clamp(curve.recall[i], 0.0, 1.0), std::clamp(curve.precision[i], 0.0, 1.0)));
    }
    flush();
  }

  // Legend in the lower left of the plot area (PR curves are mostly high at low recall).
  const int line_h = 22;
  const int lx = left + 15, ly = top + ph - 15 - line_h * static_cast<int>(curves.size());
  int legend_w = 0;
  for (const PrCurve& c : curves) {
    int base = 0;
    legend_w = std::max(legend_w, cv::getTextSize(c.label, font, 0.5, 1, &base).width);
  }
  if (!curves.empty()) {
    cv::rectangle(img, cv::Point(lx - 8, ly - 8),
                  cv::Point(lx + 40 + legend_w + 8, ly + line_h * static_cast<int>(curves.size())),
                  cv::Scalar(255, 255, 255), cv::FILLED);
    cv::rectangle(img, cv::Point(lx - 8, ly - 8),
                  cv::Point(lx + 40 + legend_w + 8, ly + line_h * static_cast<int>(curves.size())),
                  cv::Scalar(160, 160, 160), 1);
  }
  for (size_t c = 0; c < curves.size(); ++c) {
    const int y = ly + line_h * static_cast<int>(c) + line_h / 2;
    cv::line(img, cv::Point(lx, y), cv::Point(lx + 30, y), kColours[c % n_colours], 2, cv::LINE_AA);
    cv::putText(img, curves[c].label, cv::Point(lx + 40, y + 5), font, 0.5, axis, 1, cv::LINE_AA);
  }
  return img;
}

}  // namespace data
}  // namespace jfd3
