#include "jfd3/kernels/hpf.h"

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/activation.h"

namespace jfd3 {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstRowMap = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
using RowMap = Eigen::Map<RowMatrix, 0, Eigen::OuterStride<>>;

constexpr double kTwoPi = 6.283185307179586476925286766559;

ConstRowMap cmap(const float* p, int64_t rows, int64_t cols, int64_t stride) {
  return ConstRowMap(p, rows, cols, Eigen::OuterStride<>(stride));
}
RowMap map(float* p, int64_t rows, int64_t cols, int64_t stride) {
  return RowMap(p, rows, cols, Eigen::OuterStride<>(stride));
}

// cos / sin(2π·k·t/n) for k in [k0, k1), t in [0, n), optionally divided by `scale`.
void dft_tables(int64_t n, int64_t k0, int64_t k1, double scale, Tensor& c, Tensor& s) {
  c.reshape(Shape{k1 - k0, n});
  s.reshape(Shape{k1 - k0, n});
  for (int64_t k = k0; k < k1; ++k) {
    for (int64_t t = 0; t < n; ++t) {
      const double phase = static_cast<double>((k * t) % n) * (kTwoPi / static_cast<double>(n));
      c[(k - k0) * n + t] = static_cast<float>(std::cos(phase) / scale);
      s[(k - k0) * n + t] = static_cast<float>(std::sin(phase) / scale);
    }
  }
}

}  // namespace

float fftfreq(int64_t n, int64_t k) {
  // torch computes float32(k') * float32(1/n), not the correctly rounded k'/n.
  const int64_t kk = k < (n + 1) / 2 ? k : k - n;
  return static_cast<float>(kk) * static_cast<float>(1.0 / static_cast<double>(n));
}

// sqrt(fx² + fy²) rounded as torch does it: each square rounded to float, then the sum, then the
// root. The squares are stored through volatile so that the compiler cannot contract
// fx·fx + fy·fy into one fused multiply-add (GCC does with -march=x86-64-v3), which rounds once
// less and moves some radii by an ulp (and can move bins across the threshold). Prepare-time only.
static float radius_of(float fy, float fx) {
  const volatile float sy = fy * fy;
  const volatile float sx = fx * fx;
  return std::sqrt(sx + sy);
}

void frequency_radius(int64_t h, int64_t w, TensorView r) {
  for (int64_t ky = 0; ky < h; ++ky) {
    for (int64_t kx = 0; kx < w; ++kx) r[ky * w + kx] = radius_of(fftfreq(h, ky), fftfreq(w, kx));
  }
}

float hpf_mask_value(const HpfParams& p, float radius) {
  const float threshold = sigmoid(p.cutoff);
  if (p.mode == HpfMode::kHard) return radius >= threshold ? 1.0f : 0.0f;
  return sigmoid((radius - threshold) / p.temperature);
}

void hpf_ref(ConstTensorView x, const HpfParams& p, TensorView y) {
  const int64_t c = x.dim(0), h = x.dim(1), w = x.dim(2), hw = h * w;
  // exp(−2πi·m/(H·W)) for every m: the phase ky·t/H + kx·s/W is reduced to an integer m mod H·W.
  std::vector<double> cos_t(hw), sin_t(hw);
  for (int64_t m = 0; m < hw; ++m) {
    cos_t[m] = std::cos(kTwoPi * static_cast<double>(m) / static_cast<double>(hw));
    sin_t[m] = std::sin(kTwoPi * static_cast<double>(m) / static_cast<double>(hw));
  }
  auto phase = [&](int64_t ky, int64_t kx, int64_t t, int64_t s) {
    return (((ky * t) % h) * w + ((kx * s) % w) * h) % hw;
  };
  std::vector<double> spec_re(hw), spec_im(hw), mask(hw);
  for (int64_t ky = 0; ky < h; ++ky) {
    for (int64_t kx = 0; kx < w; ++kx) {
      mask[ky * w + kx] = hpf_mask_value(p, radius_of(fftfreq(h, ky), fftfreq(w, kx)));
    }
  }
  std::vector<int64_t> bins;  // the bins with a non-zero mask
  for (int64_t k = 0; k < hw; ++k) {
    if (mask[k] != 0.0) bins.push_back(k);
  }
  for (int64_t ch = 0; ch < c; ++ch) {
    const float* xc = x.data() + ch * hw;
    // Y[ky, kx] = Σ_{t,s} x[t, s]·exp(−2πi(ky·t/H + kx·s/W)), masked.
    for (const int64_t k : bins) {
      const int64_t ky = k / w, kx = k % w;
      double re = 0.0, im = 0.0;
      for (int64_t t = 0; t < h; ++t) {
        for (int64_t s = 0; s < w; ++s) {
          const int64_t m = phase(ky, kx, t, s);
          re += xc[t * w + s] * cos_t[m];
          im -= xc[t * w + s] * sin_t[m];
        }
      }
      spec_re[k] = mask[k] * re;
      spec_im[k] = mask[k] * im;
    }
    // y[t, s] = Re Σ_{ky,kx} M·Y·exp(+2πi(ky·t/H + kx·s/W)) / (H·W).
    for (int64_t t = 0; t < h; ++t) {
      for (int64_t s = 0; s < w; ++s) {
        double acc = 0.0;
        for (const int64_t k : bins) {
          const int64_t m = phase(k / w, k % w, t, s);
          acc += spec_re[k] * cos_t[m] - spec_im[k] * sin_t[m];
        }
        y[(ch * h + t) * w + s] = static_cast<float>(acc / static_cast<double>(hw));
      }
    }
  }
}

void HighPassFilter::prepare(int64_t channels, int64_t h, int64_t w) {
  if (channels < 1 || h < 1 || w < 1) {
    throw Error("HighPassFilter", "bad input size [" + std::to_string(channels) + ", " +
                                      std::to_string(h) + ", " + std::to_string(w) + "]");
  }
  if (p_.mode == HpfMode::kSoft && !(p_.temperature > 0.0f)) {
    throw Error("HighPassFilter", "soft mode needs temperature > 0");
  }
  c_ = channels;
  h_ = h;
  w_ = w;
  Tensor radius(Shape{h, w});
  frequency_radius(h, w, radius.view());
  // The band: the smallest row/column ranges holding every passing bin. Hard-mask passing rows are
  // those with large |fy| (a contiguous run around H/2); bins inside the rectangle that fail the
  // test are zeroed by the mask, so [min, max] loses nothing either way.
  ky0_ = h;
  ky1_ = 0;
  kx0_ = w;
  kx1_ = 0;
  passing_ = 0;
  for (int64_t ky = 0; ky < h; ++ky) {
    for (int64_t kx = 0; kx < w; ++kx) {
      if (hpf_mask_value(p_, radius[ky * w + kx]) == 0.0f) continue;
      ++passing_;
      ky0_ = std::min(ky0_, ky);
      ky1_ = std::max(ky1_, ky + 1);
      kx0_ = std::min(kx0_, kx);
      kx1_ = std::max(kx1_, kx + 1);
    }
  }
  if (passing_ == 0) ky0_ = ky1_ = kx0_ = kx1_ = 0;
  const int64_t ny = ky1_ - ky0_, nx = kx1_ - kx0_;
  dft_tables(h, ky0_, ky1_, 1.0, ch_, sh_);
  dft_tables(w, kx0_, kx1_, 1.0, cw_, sw_);
  dft_tables(w, kx0_, kx1_, static_cast<double>(h * w), cwi_, swi_);
  mask_.reshape(Shape{ny, nx});
  for (int64_t a = 0; a < ny; ++a) {
    for (int64_t b = 0; b < nx; ++b) {
      mask_[a * nx + b] = hpf_mask_value(p_, radius[(ky0_ + a) * w + kx0_ + b]);
    }
  }
  pr_.reshape(Shape{channels, ny, w});
  pi_.reshape(Shape{channels, ny, w});
  ar_.reshape(Shape{channels, ny, nx});
  ai_.reshape(Shape{channels, ny, nx});
  qr_.reshape(Shape{channels, h, nx});
  qi_.reshape(Shape{channels, h, nx});
}

void HighPassFilter::forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
  const Shape want{c_, h_, w_};
  if (x.shape() != want || y.shape() != want) {
    throw Error("HighPassFilter", "input " + x.shape().str() + " / output " + y.shape().str() +
                                      " but prepared for " + want.str());
  }
  const int64_t h = h_, w = w_, hw = h * w, ny = ky1_ - ky0_, nx = kx1_ - kx0_;
  if (passing_ == 0) {
    std::fill(y.data(), y.data() + y.numel(), 0.0f);
    return;
  }
  // Forward transform of the band, one channel per task (it is the smaller half of the work).
  pool.parallel_for(c_, [&](int64_t begin, int64_t end) {
    for (int64_t c = begin; c < end; ++c) {
      const ConstRowMap xc = cmap(x.data() + c * hw, h, w, w);
      RowMap pr = map(pr_.data() + c * ny * w, ny, w, w);
      RowMap pi = map(pi_.data() + c * ny * w, ny, w, w);
      RowMap ar = map(ar_.data() + c * ny * nx, ny, nx, nx);
      RowMap ai = map(ai_.data() + c * ny * nx, ny, nx, nx);
      const ConstRowMap chm = cmap(ch_.data(), ny, h, h), shm = cmap(sh_.data(), ny, h, h);
      const ConstRowMap cwm = cmap(cw_.data(), nx, w, w), swm = cmap(sw_.data(), nx, w, w);
      const ConstRowMap m = cmap(mask_.data(), ny, nx, nx);
      // P = E_H[Ky]·x = C_H·x − i·S_H·x, kept as pr = Re P, pi = −Im P (plain products,
      // which Eigen evaluates without a temporary).
      pr.noalias() = chm * xc;
      pi.noalias() = shm * xc;
      // A = P·E_W[Kx]ᵀ = (Pr + i·Pi)(C_Wᵀ − i·S_Wᵀ), kept as ar = Re A, ai = −Im A; then M ⊙ A.
      ar.noalias() = pr * cwm.transpose();
      ar.noalias() -= pi * swm.transpose();
      ai.noalias() = pi * cwm.transpose();
      ai.noalias() += pr * swm.transpose();
      ar.array() *= m.array();
      ai.array() *= m.array();
    }
  });
  // Inverse, split over output rows of every channel (bi = −Im B, qi = −Im Q as above):
  //   Q = E_H[Ky]ᴴ·B = (C_Hᵀ + i·S_Hᵀ)(Br + i·Bi),  HF = Re(Q·(C_W + i·S_W)) / (H·W).
  constexpr int64_t kRows = 16;
  const int64_t blocks = (h + kRows - 1) / kRows;
  pool.parallel_for(c_ * blocks, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t c = task / blocks, r0 = (task % blocks) * kRows;
      const int64_t n = std::min(kRows, h - r0);
      const ConstRowMap br = cmap(ar_.data() + c * ny * nx, ny, nx, nx);
      const ConstRowMap bi = cmap(ai_.data() + c * ny * nx, ny, nx, nx);
      const auto cht = cmap(ch_.data() + r0, ny, n, h).transpose();  // C_Hᵀ rows r0..r0+n
      const auto sht = cmap(sh_.data() + r0, ny, n, h).transpose();
      RowMap qr = map(qr_.data() + (c * h + r0) * nx, n, nx, nx);
      RowMap qi = map(qi_.data() + (c * h + r0) * nx, n, nx, nx);
      qr.noalias() = cht * br;
      qr.noalias() += sht * bi;
      qi.noalias() = cht * bi;
      qi.noalias() -= sht * br;
      RowMap yc = map(y.data() + c * hw + r0 * w, n, w, w);
      yc.noalias() = qr * cmap(cwi_.data(), nx, w, w);
      yc.noalias() += qi * cmap(swi_.data(), nx, w, w);
    }
  });
}

}  // namespace jfd3
