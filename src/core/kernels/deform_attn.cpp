#include "jfd3/kernels/deform_attn.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "jfd3/error.h"
#include "vec8.h"

namespace jfd3 {
namespace {

constexpr int kMaxHeadDim = 64;

void check(ConstTensorView memory, ConstTensorView ref, ConstTensorView sampling,
           const DeformAttnParams& p, ConstTensorView out, const char* where) {
  const int total = p.total_points();
  bool ok = memory.rank() == 2 && ref.rank() == 2 && ref.dim(1) == 4 && sampling.rank() == 2 &&
            out.rank() == 2 && p.heads > 0 && p.num_levels > 0 &&
            p.num_levels <= DeformAttnParams::kMaxLevels && total > 0 &&
            total <= DeformAttnParams::kMaxPoints && memory.dim(1) % p.heads == 0 &&
            memory.dim(1) / p.heads <= kMaxHeadDim && out.dim(1) == memory.dim(1) &&
            out.dim(0) == ref.dim(0) && sampling.dim(0) == ref.dim(0) &&
            sampling.dim(1) == int64_t(p.heads) * total * 3;
  for (int l = 0; ok && l < p.num_levels; ++l) {
    const DeformAttnParams::Level& lv = p.levels[l];
    ok = lv.h > 0 && lv.w > 0 && lv.start >= 0 && lv.start + lv.h * lv.w <= memory.dim(0);
  }
  if (!ok) {
    throw Error(where, "memory " + memory.shape().str() + ", ref " + ref.shape().str() +
                           ", sampling " + sampling.shape().str() + ", out " + out.shape().str() +
                           " do not fit " + std::to_string(p.heads) + " heads × " +
                           std::to_string(total) + " points over " + std::to_string(p.num_levels) +
                           " levels");
  }
}

// The grid_sample pixel coordinate of a normalised location, in PyTorch's operation order:
// grid = 2u − 1, then ((grid + 1)·size − 1)/2 (= u·size − 0.5 up to rounding).
inline float unnormalize(float u, int64_t size) {
  const float g = 2.0f * u - 1.0f;
  return ((g + 1.0f) * float(size) - 1.0f) * 0.5f;
}

// Soft-max of n logits into a.
inline void softmax(const float* logits, int n, float* a) {
  float m = logits[0];
  for (int j = 1; j < n; ++j) m = std::max(m, logits[j]);
  float sum = 0.0f;
  for (int j = 0; j < n; ++j) {
    a[j] = std::exp(logits[j] - m);
    sum += a[j];
  }
  const float inv = 1.0f / sum;
  for (int j = 0; j < n; ++j) a[j] *= inv;
}

// The head's features as NV vectors of 8 (hd = 8·NV), the accumulators in registers; NV = 0:
// any hd up to kMaxHeadDim, in a plain array.
template <int NV>
struct HeadAcc {
  detail::V8 v[NV] = {};
  void axpy(const float* m, float weight, int64_t) {
    for (int n = 0; n < NV; ++n) v[n] += weight * detail::load8(m + 8 * n);
  }
  void store(float* out, int64_t) const {
    for (int n = 0; n < NV; ++n) detail::store8(out + 8 * n, v[n]);
  }
};
template <>
struct HeadAcc<0> {
  float v[kMaxHeadDim] = {};
  void axpy(const float* m, float weight, int64_t hd) {
    for (int64_t c = 0; c < hd; ++c) v[c] += weight * m[c];
  }
  void store(float* out, int64_t hd) const { std::memcpy(out, v, sizeof(float) * hd); }
};

// One query: all heads, all points.
template <int NV>
void sample_query(const float* memory, int64_t d, const float* r, const float* s,
                  const DeformAttnParams& p, float* out) {
  const int total = p.total_points();
  const int64_t hd = d / p.heads;
  const float* offsets = s;                                // [heads, P, 2]
  const float* logits = s + int64_t(p.heads) * total * 2;  // [heads, P]
  float alpha[DeformAttnParams::kMaxPoints];
  for (int h = 0; h < p.heads; ++h) {
    softmax(logits + h * total, total, alpha);
    HeadAcc<NV> acc;
    int point = 0;
    for (int l = 0; l < p.num_levels; ++l) {
      const DeformAttnParams::Level& lv = p.levels[l];
      const float scale = 1.0f / float(lv.points);
      const float* level = memory + lv.start * d + h * hd;
      for (int k = 0; k < lv.points; ++k, ++point) {
        const float* off = offsets + (int64_t(h) * total + point) * 2;
        // PyTorch: ref.xy + offsets · (1/P_l) · ref.wh · offset_scale, left to right.
        const float ux = r[0] + off[0] * scale * r[2] * p.offset_scale;
        const float uy = r[1] + off[1] * scale * r[3] * p.offset_scale;
        const float px = unnormalize(ux, lv.w), py = unnormalize(uy, lv.h);
        // Every tap of a point outside (−1, size) is outside the map (or has weight 0); this also
        // keeps NaN / ±inf away from the integer conversion below.
        if (!(px > -1.0f && px < float(lv.w) && py > -1.0f && py < float(lv.h))) continue;
        const float fx = std::floor(px), fy = std::floor(py);
        const int64_t x0 = int64_t(fx), y0 = int64_t(fy);
        // grid_sample's corner weights (nw, ne, sw, se).
        const float ex = px - fx, ey = py - fy;
        const float w_nw = (1.0f - ex) * (1.0f - ey), w_ne = ex * (1.0f - ey);
        const float w_sw = (1.0f - ex) * ey, w_se = ex * ey;
        const float a = alpha[point];
        const bool in_x0 = x0 >= 0 && x0 < lv.w, in_x1 = x0 + 1 >= 0 && x0 + 1 < lv.w;
        const bool in_y0 = y0 >= 0 && y0 < lv.h, in_y1 = y0 + 1 >= 0 && y0 + 1 < lv.h;
        if (in_y0 && in_x0) acc.axpy(level + (y0 * lv.w + x0) * d, a * w_nw, hd);
        if (in_y0 && in_x1) acc.axpy(level + (y0 * lv.w + x0 + 1) * d, a * w_ne, hd);
        if (in_y1 && in_x0) acc.axpy(level + ((y0 + 1) * lv.w + x0) * d, a * w_sw, hd);
        if (in_y1 && in_x1) acc.axpy(level + ((y0 + 1) * lv.w + x0 + 1) * d, a * w_se, hd);
      }
    }
    acc.store(out + h * hd, hd);
  }
}

}  // namespace

int DeformAttnParams::total_points() const {
  int n = 0;
  for (int l = 0; l < num_levels; ++l) n += levels[l].points;
  return n;
}

void deform_attn_ref(ConstTensorView memory, ConstTensorView ref, ConstTensorView sampling,
                     const DeformAttnParams& p, TensorView out) {
  check(memory, ref, sampling, p, out, "deform_attn_ref");
  const int64_t d = memory.dim(1), hd = d / p.heads;
  const int total = p.total_points();
  for (int64_t q = 0; q < ref.dim(0); ++q) {
    const float* r = ref.row(q);
    const float* s = sampling.row(q);
    for (int h = 0; h < p.heads; ++h) {
      const float* logit = s + int64_t(p.heads) * total * 2 + h * total;
      float m = -INFINITY, sum = 0.0f;
      for (int j = 0; j < total; ++j) m = std::max(m, logit[j]);
      for (int j = 0; j < total; ++j) sum += std::exp(logit[j] - m);
      for (int64_t c = 0; c < hd; ++c) out[q * d + h * hd + c] = 0.0f;
      int point = 0;
      for (int l = 0; l < p.num_levels; ++l) {
        const DeformAttnParams::Level& lv = p.levels[l];
        for (int k = 0; k < lv.points; ++k, ++point) {
          const float alpha = std::exp(logit[point] - m) / sum;
          const float* off = s + (int64_t(h) * total + point) * 2;
          const float lx = r[0] + off[0] / float(lv.points) * r[2] * p.offset_scale;
          const float ly = r[1] + off[1] / float(lv.points) * r[3] * p.offset_scale;
          const float px = lx * float(lv.w) - 0.5f, py = ly * float(lv.h) - 0.5f;
          if (!(px > -1.0f && px < float(lv.w) && py > -1.0f && py < float(lv.h))) continue;
          const int64_t x0 = int64_t(std::floor(px)), y0 = int64_t(std::floor(py));
          for (int64_t yy = y0; yy <= y0 + 1; ++yy) {
            for (int64_t xx = x0; xx <= x0 + 1; ++xx) {
              if (yy < 0 || yy >= lv.h || xx < 0 || xx >= lv.w) continue;
              const float wgt =
                  (1.0f - std::fabs(px - float(xx))) * (1.0f - std::fabs(py - float(yy)));
              const float* v = memory.row(lv.start + yy * lv.w + xx) + h * hd;
              for (int64_t c = 0; c < hd; ++c) out[q * d + h * hd + c] += alpha * wgt * v[c];
            }
          }
        }
      }
    }
  }
}

void deform_attn(ConstTensorView memory, ConstTensorView ref, ConstTensorView sampling,
                 const DeformAttnParams& p, TensorView out, ThreadPool& pool) {
  check(memory, ref, sampling, p, out, "deform_attn");
  const int64_t d = memory.dim(1), hd = d / p.heads;
  // D-FINE-N's heads are 16 wide (128 / 8): two vectors in registers.
  auto* query = hd == 16 ? &sample_query<2> : hd == 8 ? &sample_query<1> : &sample_query<0>;
  pool.parallel_for(
      ref.dim(0),
      [&](int64_t begin, int64_t end) {
        for (int64_t q = begin; q < end; ++q) {
          query(memory.data(), d, ref.row(q), sampling.row(q), p, out.row(q));
        }
      },
      8);
}

}  // namespace jfd3
