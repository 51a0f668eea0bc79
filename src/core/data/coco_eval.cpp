#include "jfd3/data/coco_eval.h"

#include <algorithm>
#include <cfloat>
#include <map>
#include <numeric>

#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace {

// numpy.linspace(start, stop, num): start + i * ((stop - start) / (num - 1)), the last = stop.
std::vector<double> linspace(double start, double stop, int num) {
  std::vector<double> v(num);
  const double step = (stop - start) / (num - 1);
  for (int i = 0; i < num; ++i) v[i] = static_cast<double>(i) * step + start;
  v[num - 1] = stop;
  return v;
}

// The argsort(kind="mergesort") of -score: indices by descending score, ties in input order.
template <typename Score>
std::vector<size_t> order_by_score(size_t n, Score score) {
  std::vector<size_t> idx(n);
  std::iota(idx.begin(), idx.end(), 0);
  std::stable_sort(idx.begin(), idx.end(), [&](size_t a, size_t b) { return score(a) > score(b); });
  return idx;
}

// Mean of the entries > -1 (pycocotools' np.mean(s[s > -1])), -1 when none.
class DefinedMean {
 public:
  void add(double v) {
    if (v > -1) {
      sum_ += v;
      ++n_;
    }
  }
  double value() const { return n_ ? sum_ / static_cast<double>(n_) : -1.0; }

 private:
  double sum_ = 0;
  size_t n_ = 0;
};

}  // namespace

EvalParams EvalParams::coco() {
  EvalParams p;
  p.iou_thrs = linspace(0.5, 0.95, 10);
  p.rec_thrs = linspace(0.0, 1.0, 101);
  p.max_dets = {1, 10, 100};
  p.area_rngs = {{0.0, 1e10}, {0.0, 32.0 * 32.0}, {32.0 * 32.0, 96.0 * 96.0}, {96.0 * 96.0, 1e10}};
  p.area_labels = {"all", "small", "medium", "large"};
  return p;
}

double box_iou(const double* d, const double* g, bool gt_is_crowd) {
  // Same operations, in the same order, as bbIou in pycocotools' maskApi.c.
  const double ga = g[2] * g[3];
  const double da = d[2] * d[3];
  const double w = std::min(d[2] + d[0], g[2] + g[0]) - std::max(d[0], g[0]);
  if (w <= 0) return 0.0;
  const double h = std::min(d[3] + d[1], g[3] + g[1]) - std::max(d[1], g[1]);
  if (h <= 0) return 0.0;
  const double i = w * h;
  const double u = gt_is_crowd ? da : da + ga - i;
  return i / u;
}

CocoEvaluator::CocoEvaluator(const CocoDataset& gt, const std::vector<CocoAnnotation>& dt,
                             EvalParams params)
    : params_(std::move(params)) {
  for (const CocoCategory& c : gt.categories) cat_ids_.push_back(c.id);
  std::sort(cat_ids_.begin(), cat_ids_.end());
  for (const CocoImage& im : gt.images) image_ids_.push_back(im.id);
  std::sort(image_ids_.begin(), image_ids_.end());

  const size_t K = cat_ids_.size(), A = params_.area_rngs.size(), I = image_ids_.size();
  const size_t T = params_.iou_thrs.size();
  const size_t max_det = static_cast<size_t>(params_.max_dets.back());
  std::map<int64_t, size_t> k_of, i_of;
  for (size_t k = 0; k < K; ++k) k_of[cat_ids_[k]] = k;
  for (size_t i = 0; i < I; ++i) i_of[image_ids_[i]] = i;

  // Annotations per (category, image), in input order (pycocotools' _gts / _dts).
  std::vector<std::vector<const CocoAnnotation*>> gts(K * I), dts(K * I);
  for (const CocoAnnotation& a : gt.annotations) {
    auto k = k_of.find(a.category_id);
    auto i = i_of.find(a.image_id);
    if (k == k_of.end() || i == i_of.end()) continue;
    gts[k->second * I + i->second].push_back(&a);
  }
  for (const CocoAnnotation& a : dt) {
    auto k = k_of.find(a.category_id);
    auto i = i_of.find(a.image_id);
    if (k == k_of.end()) continue;  // pycocotools evaluates the GT's categories only
    if (i == i_of.end()) {
      throw Error("", "detection " + std::to_string(a.id) + ": image_id " +
                          std::to_string(a.image_id) + " is not an image of the ground truth");
    }
    dts[k->second * I + i->second].push_back(&a);
  }

  evals_.resize(K * A * I);
  for (size_t k = 0; k < K; ++k) {
    for (size_t i = 0; i < I; ++i) {
      const std::vector<const CocoAnnotation*>& g_in = gts[k * I + i];
      const std::vector<const CocoAnnotation*>& d_in = dts[k * I + i];
      if (g_in.empty() && d_in.empty()) continue;

      // Detections by descending score, cut to maxDets (computeIoU and evaluateImg agree).
      std::vector<const CocoAnnotation*> d_sorted;
      for (size_t j : order_by_score(d_in.size(), [&](size_t j) { return d_in[j]->score; })) {
        if (d_sorted.size() == max_det) break;
        d_sorted.push_back(d_in[j]);
      }
      const size_t D = d_sorted.size(), G = g_in.size();
      std::vector<double> ious(D * G);  // [D][G], GT in input order
      for (size_t d = 0; d < D; ++d) {
        const double db[4] = {d_sorted[d]->x, d_sorted[d]->y, d_sorted[d]->w, d_sorted[d]->h};
        for (size_t g = 0; g < G; ++g) {
          const double gb[4] = {g_in[g]->x, g_in[g]->y, g_in[g]->w, g_in[g]->h};
          ious[d * G + g] = box_iou(db, gb, g_in[g]->iscrowd);
        }
      }

      for (size_t a = 0; a < A; ++a) {
        const double lo = params_.area_rngs[a].first, hi = params_.area_rngs[a].second;
        auto outside = [&](double area) { return area < lo || area > hi; };
        // GT order: not ignored first, then ignored (stable).
        std::vector<uint8_t> ignore_in(G);
        for (size_t g = 0; g < G; ++g) ignore_in[g] = g_in[g]->iscrowd || outside(g_in[g]->area);
        std::vector<size_t> g_order(G);
        std::iota(g_order.begin(), g_order.end(), 0);
        std::stable_sort(g_order.begin(), g_order.end(),
                         [&](size_t x, size_t y) { return ignore_in[x] < ignore_in[y]; });

        ImageEval& e = evals_[(k * A + a) * I + i];
        e.present = true;
        e.gt_ignored.resize(G);
        for (size_t g = 0; g < G; ++g) e.gt_ignored[g] = ignore_in[g_order[g]];
        e.dt_scores.resize(D);
        for (size_t d = 0; d < D; ++d) e.dt_scores[d] = d_sorted[d]->score;
        e.dt_matched.assign(T * D, 0);
        e.dt_ignored.assign(T * D, 0);

        std::vector<uint8_t> gt_matched(G);
        for (size_t t = 0; t < T; ++t) {
          std::fill(gt_matched.begin(), gt_matched.end(), 0);
          for (size_t d = 0; d < D; ++d) {
            double best = std::min(params_.iou_thrs[t], 1 - 1e-10);
            long m = -1;
            for (size_t g = 0; g < G; ++g) {
              const CocoAnnotation& gg = *g_in[g_order[g]];
              if (gt_matched[g] && !gg.iscrowd) continue;
              if (m > -1 && !e.gt_ignored[m] && e.gt_ignored[g]) break;
              const double iou = ious[d * G + g_order[g]];
              if (iou < best) continue;
              best = iou;
              m = static_cast<long>(g);
            }
            if (m == -1) continue;
            e.dt_ignored[t * D + d] = e.gt_ignored[m];
            e.dt_matched[t * D + d] = 1;
            gt_matched[m] = 1;
          }
          for (size_t d = 0; d < D; ++d) {
            if (!e.dt_matched[t * D + d] && outside(d_sorted[d]->area)) e.dt_ignored[t * D + d] = 1;
          }
        }
      }
    }
  }
}

CocoEvaluator::Accumulated CocoEvaluator::accumulate_all() const { return accumulate(image_ids_); }

CocoEvaluator::Accumulated CocoEvaluator::accumulate(const std::vector<int64_t>& ids) const {
  // Image positions in id order, as pycocotools' sorted p.imgIds.
  std::vector<size_t> images;
  images.reserve(ids.size());
  for (int64_t id : ids) {
    auto it = std::lower_bound(image_ids_.begin(), image_ids_.end(), id);
    if (it == image_ids_.end() || *it != id) {
      throw Error("", "image id " + std::to_string(id) + " is not an image of the ground truth");
    }
    images.push_back(static_cast<size_t>(it - image_ids_.begin()));
  }
  std::sort(images.begin(), images.end());
  images.erase(std::unique(images.begin(), images.end()), images.end());

  Accumulated acc;
  acc.T = static_cast<int>(params_.iou_thrs.size());
  acc.R = static_cast<int>(params_.rec_thrs.size());
  acc.K = static_cast<int>(cat_ids_.size());
  acc.A = static_cast<int>(params_.area_rngs.size());
  acc.M = static_cast<int>(params_.max_dets.size());
  acc.precision.assign(static_cast<size_t>(acc.T) * acc.R * acc.K * acc.A * acc.M, -1.0);
  acc.recall.assign(static_cast<size_t>(acc.T) * acc.K * acc.A * acc.M, -1.0);

  struct Det {
    double score;
    const ImageEval* e;
    size_t d;
  };
  for (int k = 0; k < acc.K; ++k) {
    for (int a = 0; a < acc.A; ++a) {
      for (int m = 0; m < acc.M; ++m) {
        const size_t max_det = static_cast<size_t>(params_.max_dets[m]);
        std::vector<Det> dets;
        size_t npig = 0;
        bool any = false;
        for (size_t i : images) {
          const ImageEval& e = image_eval(k, a, i);
          if (!e.present) continue;
          any = true;
          const size_t D = std::min(max_det, e.dt_scores.size());
          for (size_t d = 0; d < D; ++d) dets.push_back({e.dt_scores[d], &e, d});
          for (uint8_t ig : e.gt_ignored) npig += ig ? 0 : 1;
        }
        if (!any || npig == 0) continue;
        const std::vector<size_t> order =
            order_by_score(dets.size(), [&](size_t j) { return dets[j].score; });
        const size_t nd = order.size();
        std::vector<double> rc(nd), pr(nd);
        for (int t = 0; t < acc.T; ++t) {
          double tp = 0, fp = 0;
          for (size_t j = 0; j < nd; ++j) {
            const Det& det = dets[order[j]];
            const size_t D = det.e->dt_scores.size();
            const bool ignored = det.e->dt_ignored[t * D + det.d];
            const bool matched = det.e->dt_matched[t * D + det.d];
            if (!ignored) (matched ? tp : fp) += 1;
            rc[j] = tp / static_cast<double>(npig);
            pr[j] = tp / (fp + tp + DBL_EPSILON);  // np.spacing(1) == DBL_EPSILON
          }
          acc.rc(t, k, a, m) = nd ? rc[nd - 1] : 0.0;
          for (size_t j = nd; j-- > 1;) pr[j - 1] = std::max(pr[j - 1], pr[j]);
          for (int r = 0; r < acc.R; ++r) {
            // np.searchsorted(rc, rec_thr, side="left"): the first recall >= threshold.
            const size_t j = static_cast<size_t>(
                std::lower_bound(rc.begin(), rc.end(), params_.rec_thrs[r]) - rc.begin());
            acc.p(t, r, k, a, m) = j < nd ? pr[j] : 0.0;
          }
        }
      }
    }
  }
  return acc;
}

CocoMetrics summarize(const CocoEvaluator::Accumulated& acc, const EvalParams& params,
                      int category_index) {
  const int k0 = category_index < 0 ? 0 : category_index;
  const int k1 = category_index < 0 ? acc.K : category_index + 1;
  auto index_of_max_det = [&](int n) {
    for (size_t m = 0; m < params.max_dets.size(); ++m) {
      if (params.max_dets[m] == n) return static_cast<int>(m);
    }
    throw Error("", "maxDets has no " + std::to_string(n));
  };
  // t < 0: every IoU threshold.
  auto ap = [&](int t, int a, int m) {
    DefinedMean mean;
    for (int ti = 0; ti < acc.T; ++ti) {
      if (t >= 0 && ti != t) continue;
      for (int r = 0; r < acc.R; ++r) {
        for (int k = k0; k < k1; ++k) mean.add(acc.p(ti, r, k, a, m));
      }
    }
    return mean.value();
  };
  auto ar = [&](int t, int a, int m) {
    DefinedMean mean;
    for (int ti = 0; ti < acc.T; ++ti) {
      if (t >= 0 && ti != t) continue;
      for (int k = k0; k < k1; ++k) mean.add(acc.rc(ti, k, a, m));
    }
    return mean.value();
  };
  // IoU .5 and .75 are the thresholds 0 and 5 of .50:.05:.95.
  const int m100 = index_of_max_det(100);
  CocoMetrics s;
  s.AP = ap(-1, 0, m100);
  s.AP50 = ap(0, 0, m100);
  s.AP75 = ap(5, 0, m100);
  s.AP_small = ap(-1, 1, m100);
  s.AP_medium = ap(-1, 2, m100);
  s.AP_large = ap(-1, 3, m100);
  s.AR1 = ar(-1, 0, index_of_max_det(1));
  s.AR10 = ar(-1, 0, index_of_max_det(10));
  s.AR100 = ar(-1, 0, m100);
  s.AR_small = ar(-1, 1, m100);
  s.AR_medium = ar(-1, 2, m100);
  s.AR_large = ar(-1, 3, m100);
  s.AR50 = ar(0, 0, m100);
  return s;
}

std::vector<double> precision_curve(const CocoEvaluator::Accumulated& acc, int t,
                                    int category_index) {
  const int k0 = category_index < 0 ? 0 : category_index;
  const int k1 = category_index < 0 ? acc.K : category_index + 1;
  std::vector<double> curve(acc.R);
  for (int r = 0; r < acc.R; ++r) {
    DefinedMean mean;
    for (int k = k0; k < k1; ++k) mean.add(acc.p(t, r, k, 0, acc.M - 1));
    curve[r] = mean.value();
  }
  return curve;
}

}  // namespace data
}  // namespace jfd3
