// The FSGM high-pass filter (spec §2.3.2): the float32 radius map (bit-identical to the official
// 160×160 buffer), the hard-mask bands and counts of the spec (781 / 617 bins with cutoff 0.5),
// and the band-limited fast path against the full 2-D DFT reference over swept sizes, both modes.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>
#include <sstream>

#include "jfd3/kernels/hpf.h"
#include "parity.h"

namespace {

using namespace jfd3;

Tensor random_tensor(Shape s, std::mt19937& rng) {
  std::uniform_real_distribution<float> dist(0.0f, 1.0f);  // image-like: positive, DC-heavy
  Tensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t[i] = dist(rng);
  return t;
}

TEST(Hpf, FftfreqMatchesTorch) {
  // torch.fft.fftfreq(5) = [0, .2, .4, -.4, -.2]; fftfreq(4) = [0, .25, -.5, -.25]
  EXPECT_EQ(fftfreq(5, 0), 0.0f);
  EXPECT_EQ(fftfreq(5, 2), 2.0f * 0.2f);
  EXPECT_EQ(fftfreq(5, 3), -2.0f * 0.2f);
  EXPECT_EQ(fftfreq(4, 2), -0.5f);
  EXPECT_EQ(fftfreq(160, 80), -0.5f);
  EXPECT_EQ(fftfreq(160, 79), 79.0f * static_cast<float>(1.0 / 160.0));
}

TEST(Hpf, RadiusMapEqualsOfficialBuffer) {
  const Tensor buffer(Shape{160, 160}, jfd3::testing::reference_weights().read_float(
                                           "backbone.guide.frm.HPF.freq_radius", {160, 160}));
  Tensor r(Shape{160, 160});
  frequency_radius(160, 160, r.view());
  for (int64_t i = 0; i < r.numel(); ++i) {
    ASSERT_EQ(r[i], buffer[i]) << "bin " << i / 160 << "," << i % 160;
  }
  EXPECT_EQ(r[0], 0.0f);
  EXPECT_EQ(r[80 * 160 + 80], std::sqrt(0.5f));
  EXPECT_EQ(r[1], static_cast<float>(1.0 / 160.0));
  // Non-square: the rows use fftfreq(H), the columns fftfreq(W).
  Tensor r2(Shape{128, 160});
  frequency_radius(128, 160, r2.view());
  EXPECT_EQ(r2[1 * 160 + 0], static_cast<float>(1.0 / 128.0));
  EXPECT_EQ(r2[0 * 160 + 1], static_cast<float>(1.0 / 160.0));
  EXPECT_EQ(r2[64 * 160 + 80], std::sqrt(0.5f));
}

TEST(Hpf, HardMaskBandsAndCounts) {
  struct Expect {
    int64_t h, w, passing, ky0, ky1, kx0, kx1;
  };
  // Spec §2.3.2: rows [60,100] / [48,80], columns [60,100] (closed ranges), 781 / 617 bins.
  for (const Expect& e :
       {Expect{160, 160, 781, 60, 101, 60, 101}, Expect{128, 160, 617, 48, 81, 60, 101}}) {
    HighPassFilter f(HpfParams{HpfMode::kHard, 0.5f, 0.02f});
    f.prepare(3, e.h, e.w);
    EXPECT_EQ(f.passing(), e.passing) << e.h << "x" << e.w;
    EXPECT_EQ(f.ky0(), e.ky0) << e.h << "x" << e.w;
    EXPECT_EQ(f.ky1(), e.ky1) << e.h << "x" << e.w;
    EXPECT_EQ(f.kx0(), e.kx0) << e.h << "x" << e.w;
    EXPECT_EQ(f.kx1(), e.kx1) << e.h << "x" << e.w;
    // DC is removed; the (½, ½) corner passes.
    Tensor r(Shape{e.h, e.w});
    frequency_radius(e.h, e.w, r.view());
    EXPECT_EQ(hpf_mask_value(f.params(), r[0]), 0.0f);
    EXPECT_EQ(hpf_mask_value(f.params(), r[(e.h / 2) * e.w + e.w / 2]), 1.0f);
  }
}

struct Case {
  int64_t c, h, w;
  HpfParams p;
};

std::string describe(const Case& c) {
  std::ostringstream s;
  s << "c=" << c.c << " hw=" << c.h << "x" << c.w
    << " mode=" << (c.p.mode == HpfMode::kHard ? "hard" : "soft") << " cutoff=" << c.p.cutoff
    << " temperature=" << c.p.temperature;
  return s.str();
}

TEST(Hpf, FastMatchesReference) {
  const HpfParams hard{HpfMode::kHard, 0.5f, 0.02f};
  const HpfParams hard_low{HpfMode::kHard, -1.5f, 0.02f};  // σ = 0.18: a wide band
  const HpfParams none{HpfMode::kHard, 3.0f, 0.02f};       // σ = 0.95 > max r: nothing passes
  const HpfParams soft{HpfMode::kSoft, 0.5f, 0.02f};
  const HpfParams soft_wide{HpfMode::kSoft, -0.8f, 0.1f};
  const Case cases[] = {
      {3, 8, 8, hard},     {3, 12, 20, hard},     {2, 17, 23, hard},      {3, 32, 40, hard},
      {1, 128, 160, hard}, {3, 16, 12, hard_low}, {1, 15, 9, hard_low},   {2, 12, 20, none},
      {3, 12, 20, soft},   {2, 17, 23, soft},     {1, 32, 40, soft_wide},
  };
  std::mt19937 rng(7767517);
  for (const Case& c : cases) {
    const Tensor x = random_tensor(Shape{c.c, c.h, c.w}, rng);
    Tensor ref(x.shape());
    hpf_ref(x, c.p, ref.view());
    double scale = 0.0;
    for (int64_t i = 0; i < ref.numel(); ++i) scale = std::max(scale, std::fabs(double(ref[i])));
    HighPassFilter f(c.p);
    f.prepare(c.c, c.h, c.w);
    for (int threads : {1, 3}) {
      ThreadPool pool(threads);
      Tensor y(x.shape());
      y.fill(NAN);
      f.forward(x, y.view(), pool);
      double worst = 0.0;
      for (int64_t i = 0; i < y.numel(); ++i) {
        const double d = std::fabs(double(y[i]) - double(ref[i]));
        worst = std::isnan(d) ? INFINITY : std::max(worst, d);
      }
      // float32 band sums of |x| ≤ 1 over at most H·W terms: a few 1e-7 absolute.
      EXPECT_LE(worst, 2e-6 + 1e-5 * scale)
          << describe(c) << " threads=" << threads << " scale " << scale;
    }
  }
}

}  // namespace
