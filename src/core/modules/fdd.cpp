// FDD = MIMO-UNet, base channel c = 2, two ResBlocks per level (jfd3_spec.md §2.1).
//
//   x [3,H,W] -> x½ [3,H/2,W/2], x¼ [3,H/4,W/4] (nearest ×0.5: even pixels)
//   z2 = SCM2(x½) [4,H/2]          z4 = SCM1(x¼) [8,H/4]
//   F0 = res1 = Encoder.0(ReLU(fe.0(x)))                 [2,H,W]
//   F1 = res2 = Encoder.1(FAM2(ReLU(fe.1(res1)), z2))    [4,H/2,W/2]
//   F2 = Encoder.2(FAM1(ReLU(fe.2(res2)), z4))           [8,H/4,W/4]
//   res2' = AFFs.1[½(res1), res2, 2×F2]   res1' = AFFs.0[res1, 2×res2, 4×F2]
//   z = Decoder.0(F2);  F3 = ConvsOut.0(z) + x¼           [3,H/4,W/4]  structure prior
//   z = Decoder.1(ReLU(Convs.0[ReLU(fe.3ᵀ(z)), res2']))   [4,H/2,W/2]  (ConvsOut.1 / F4 skipped)
//   z = Decoder.2(ReLU(Convs.1[ReLU(fe.4ᵀ(z)), res1']))   [2,H,W]
//   F5 = fe.5(z) + x                                      [3,H,W]  restored image, not clamped
// with ResBlock(t) = t + conv(ReLU(conv(t))), FAM(a, b) = a + merge(a ⊙ b),
// SCM_P(v) = conv1×1[v, ReLU chain 3→P/4→P/2→P/2→P−3 (3×3, 1×1, 3×3, 1×1)],
// AFF(u, v, w) = conv3×3(ReLU(conv1×1[u, v, w])); [·] is channel concatenation.
//
// Every concatenation is one preallocated [C,h,w] buffer whose channel ranges (contiguous planes)
// are written directly by their producers: the resizes of the pyramid go into the SCM inputs, the
// transposed convs and the AFF outputs into the Convs inputs. Nothing is copied to concatenate.
// The AFFs' 1×1 convs never see their upsampled inputs: a 1×1 conv over [u, up(v), up²(w)] is
// W_u·u + up(W_v·v + up(W_w·w)) (nearest upsampling commutes with a 1×1 conv), so the v and w
// parts are convolved at their own resolution and added while upsampling (add_nearest_up). At
// 640×512 that saves writing and reading twelve full-resolution channels. All convs have bias
// and no norm; every conv here is tiny (≤ 8·8·9 MACs per pixel), so Conv2d runs its direct loop.
// Every skip (the ResBlocks', FAM's, F3's and F5's "+") is added in its conv's output pass
// (Conv2d::forward_add): no separate pass over the map, no extra hand-off to the pool.
#include "jfd3/modules/fdd.h"

#include <string>

#include "jfd3/error.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/kernels/deconv.h"
#include "jfd3/kernels/elementwise.h"
#include "jfd3/kernels/resize.h"

namespace jfd3 {
namespace {

constexpr int64_t kBase = 2;  // base channel c of JFD3-N

// BasicConv `<name>.main.0`: pad k//2, bias, ReLU iff relu.
Conv2d basic_conv(const Weights& w, const std::string& name, int64_t cout, int64_t cin, int k,
                  int stride, bool relu) {
  ConvWeights cw = load_conv(w, name + ".main.0", {cout, cin, k, k});
  return Conv2d(std::move(cw), Conv2dParams::same(k / 2, stride),
                Epilogue{relu ? Act::kReLU : Act::kNone, 1.0f, 0.0f});
}

// BasicConv(transpose=True) `<name>.main.0`: ConvTranspose 4×4 stride 2 pad 1 + ReLU.
Deconv2d basic_deconv(const Weights& w, const std::string& name, int64_t cin, int64_t cout) {
  const Weights conv = w.sub(name + ".main.0");
  ConvWeights cw;
  cw.weight = conv.get("weight", {cin, cout, 4, 4});  // [Cin, Cout, kh, kw] (PyTorch layout)
  cw.bias = conv.get("bias", {cout});
  return Deconv2d(std::move(cw), Deconv2dParams::make(2, 1), Epilogue{Act::kReLU, 1.0f, 0.0f});
}

// The 1×1 conv over input channels [c0, c1) of a loaded 1×1 conv: its bias only if with_bias (the
// parts of a split conv must add it once), no activation (it comes after the sum).
Conv2d pointwise_part(const ConvWeights& whole, int64_t c0, int64_t c1, bool with_bias) {
  const int64_t cout = whole.weight.dim(0), cin = whole.weight.dim(1);
  ConvWeights part;
  part.weight.reshape(Shape{cout, c1 - c0, 1, 1});
  part.bias.reshape(Shape{cout});
  for (int64_t o = 0; o < cout; ++o) {
    for (int64_t c = c0; c < c1; ++c) {
      part.weight[o * (c1 - c0) + c - c0] = whole.weight[o * cin + c];
    }
    part.bias[o] = with_bias ? whole.bias[o] : 0.0f;
  }
  part.precision = whole.precision;
  return Conv2d(std::move(part), Conv2dParams::same(0), Epilogue{});
}

struct ResBlock {
  Conv2d conv1;  // 3×3 + ReLU
  Conv2d conv2;  // 3×3

  void load(const Weights& w, const std::string& name, int64_t c) {
    conv1 = basic_conv(w, name + ".main.0", c, c, 3, 1, true);
    conv2 = basic_conv(w, name + ".main.1", c, c, 3, 1, false);
  }
  void prepare(const Shape& s) {
    conv1.prepare(s);
    conv2.prepare(s);
  }
  // out = x + conv2(ReLU(conv1(x))); tmp is scratch of x's shape; out must not alias x.
  void forward(ConstTensorView x, TensorView tmp, TensorView out, ThreadPool& pool) const {
    conv1.forward(x, tmp, pool);
    conv2.forward_add(tmp, x, out, pool);  // the skip is added in conv2's output pass
  }
};

// EBlock / DBlock: two ResBlocks, keys `<name>.layers.{0,1}`.
struct ResLevel {
  ResBlock rb[2];

  void load(const Weights& w, const std::string& name, int64_t c) {
    rb[0].load(w, name + ".layers.0", c);
    rb[1].load(w, name + ".layers.1", c);
  }
  void prepare(const Shape& s) {
    rb[0].prepare(s);
    rb[1].prepare(s);
  }
  // x -> mid -> out (three distinct buffers besides tmp; out may be a slice of a concat buffer).
  void forward(ConstTensorView x, TensorView tmp, TensorView mid, TensorView out,
               ThreadPool& pool) const {
    rb[0].forward(x, tmp, mid, pool);
    rb[1].forward(mid, tmp, out, pool);
  }
};

struct Scm {
  Conv2d main[4];
  Conv2d conv;
  int64_t planes = 0;

  void load(const Weights& w, const std::string& name, int64_t p) {
    planes = p;
    main[0] = basic_conv(w, name + ".main.0", p / 4, 3, 3, 1, true);
    main[1] = basic_conv(w, name + ".main.1", p / 2, p / 4, 1, 1, true);
    main[2] = basic_conv(w, name + ".main.2", p / 2, p / 2, 3, 1, true);
    main[3] = basic_conv(w, name + ".main.3", p - 3, p / 2, 1, 1, true);
    conv = basic_conv(w, name + ".conv", p, p, 1, 1, false);
  }
  void prepare(int64_t h, int64_t w, Tensor& t0, Tensor& t1, Tensor& t2, Workspace* ws) {
    place_or_reshape(ws, t0, Shape{planes / 4, h, w});
    place_or_reshape(ws, t1, Shape{planes / 2, h, w});
    place_or_reshape(ws, t2, Shape{planes / 2, h, w});
    main[0].prepare(Shape{3, h, w});
    main[1].prepare(t0.shape());
    main[2].prepare(t1.shape());
    main[3].prepare(t2.shape());
    conv.prepare(Shape{planes, h, w});
  }
  // cat [P,h,w] holds the image in channels 0..2; the chain fills 3..P−1; out = conv(cat).
  void forward(Tensor& cat, Tensor& t0, Tensor& t1, Tensor& t2, TensorView out,
               ThreadPool& pool) const {
    main[0].forward(channels(cat, 0, 3), t0.view(), pool);
    main[1].forward(t0, t1.view(), pool);
    main[2].forward(t1, t2.view(), pool);
    main[3].forward(t2, channels(cat, 3, planes - 3), pool);
    conv.forward(cat, out, pool);
  }
};

}  // namespace

struct Fdd::Impl {
  // Weights, named as in the state_dict.
  Conv2d feat_extract0, feat_extract1, feat_extract2, feat_extract5;
  Deconv2d feat_extract3, feat_extract4;
  ResLevel encoder[3], decoder[3];
  Conv2d convs0, convs1, convs_out0;
  // AFF.0 = conv3×3(ReLU(conv1×1[res1, 2×res2, 4×F2])) at full resolution, its 1×1 split by the
  // resolution of its inputs; AFF.1 = the same over [½res1, res2, 2×F2] at half resolution, split
  // into the part over ½res1 and res2 (adjacent in aff1_cat) and the part over F2.
  Conv2d aff0_conv0_full, aff0_conv0_half, aff0_conv0_quarter, aff0_conv1;
  Conv2d aff1_conv0_half, aff1_conv0_quarter, aff1_conv1;
  Conv2d fam1_merge, fam2_merge;
  Scm scm1, scm2;
  bool loaded = false;

  // Prepared size.
  int64_t h = 0, w = 0;

  // Scratch, sized by prepare() (placed in the model's Workspace when given). Full resolution
  // is one buffer of 8 channels (each 1.3 MB at 640×512) whose channel pairs change roles, see
  // forward(): [res1 | Encoder.0's scratch ×3], then [res1 | AFF.0's 1×1 | ReLU(fe.4ᵀ) | res1'],
  // then [Decoder.2's maps ×3 | ·].
  mutable Tensor full_maps;  // [8]
  // Half resolution [·,H/2,W/2]:
  mutable Tensor half_a, half_b, half_t;  // [4]
  mutable Tensor scm2_cat;                // [4] = [x½, SCM2 chain]
  mutable Tensor scm2_t0, scm2_t1, scm2_t2, z2;
  mutable Tensor aff1_cat;  // [8] = [½res1, res2 (F1), free]; later [ReLU(fe.3ᵀ), res2']
  // Quarter resolution [·,H/4,W/4]:
  mutable Tensor quarter_a, quarter_b, quarter_t, f2;  // [8]
  mutable Tensor scm1_cat;                             // [8] = [x¼, SCM1 chain]
  mutable Tensor scm1_t0, scm1_t1, scm1_t2, z4;
};

Fdd::Fdd() : impl_(std::make_unique<Impl>()) {}
Fdd::~Fdd() = default;
Fdd::Fdd(Fdd&&) noexcept = default;
Fdd& Fdd::operator=(Fdd&&) noexcept = default;

void Fdd::load(const Weights& w) {
  Impl& m = *impl_;
  const int64_t c = kBase;
  m.feat_extract0 = basic_conv(w, "feat_extract.0", c, 3, 3, 1, true);
  m.feat_extract1 = basic_conv(w, "feat_extract.1", 2 * c, c, 3, 2, true);
  m.feat_extract2 = basic_conv(w, "feat_extract.2", 4 * c, 2 * c, 3, 2, true);
  m.feat_extract3 = basic_deconv(w, "feat_extract.3", 4 * c, 2 * c);
  m.feat_extract4 = basic_deconv(w, "feat_extract.4", 2 * c, c);
  m.feat_extract5 = basic_conv(w, "feat_extract.5", 3, c, 3, 1, false);
  for (int l = 0; l < 3; ++l) {
    m.encoder[l].load(w, "Encoder." + std::to_string(l), c << l);
    m.decoder[l].load(w, "Decoder." + std::to_string(l), c << (2 - l));
  }
  m.convs0 = basic_conv(w, "Convs.0", 2 * c, 4 * c, 1, 1, true);
  m.convs1 = basic_conv(w, "Convs.1", c, 2 * c, 1, 1, true);
  m.convs_out0 = basic_conv(w, "ConvsOut.0", 3, 4 * c, 3, 1, false);
  const ConvWeights aff0 = load_conv(w, "AFFs.0.conv.0.main.0", {c, 7 * c, 1, 1});
  m.aff0_conv0_full = pointwise_part(aff0, 0, c, true);              // res1
  m.aff0_conv0_half = pointwise_part(aff0, c, 3 * c, false);         // res2
  m.aff0_conv0_quarter = pointwise_part(aff0, 3 * c, 7 * c, false);  // F2
  m.aff0_conv1 = basic_conv(w, "AFFs.0.conv.1", c, c, 3, 1, false);
  const ConvWeights aff1 = load_conv(w, "AFFs.1.conv.0.main.0", {2 * c, 7 * c, 1, 1});
  m.aff1_conv0_half = pointwise_part(aff1, 0, 3 * c, true);          // ½res1, res2
  m.aff1_conv0_quarter = pointwise_part(aff1, 3 * c, 7 * c, false);  // F2
  m.aff1_conv1 = basic_conv(w, "AFFs.1.conv.1", 2 * c, 2 * c, 3, 1, false);
  m.fam1_merge = basic_conv(w, "FAM1.merge", 4 * c, 4 * c, 3, 1, false);
  m.fam2_merge = basic_conv(w, "FAM2.merge", 2 * c, 2 * c, 3, 1, false);
  m.scm1.load(w, "SCM1", 4 * c);
  m.scm2.load(w, "SCM2", 2 * c);
  m.loaded = true;
  m.h = m.w = 0;  // the convs must be prepared again
}

void Fdd::prepare(int64_t h, int64_t w, Workspace* ws) {
  Impl& m = *impl_;
  if (!m.loaded) throw Error("Fdd", "prepare() before load()");
  if (h <= 0 || w <= 0 || h % 4 != 0 || w % 4 != 0) {
    throw Error("Fdd", "input " + std::to_string(h) + "x" + std::to_string(w) +
                           " must be a positive multiple of 4 in both dimensions");
  }
  const int64_t c = kBase, h2 = h / 2, w2 = w / 2, h4 = h / 4, w4 = w / 4;
  m.h = h;
  m.w = w;
  const Shape full{c, h, w}, half{2 * c, h2, w2}, quarter{4 * c, h4, w4};
  // Placement order is the arena layout: keep it.
  place_or_reshape(ws, m.full_maps, Shape{4 * c, h, w});
  for (Tensor* t : {&m.half_a, &m.half_b, &m.half_t, &m.scm2_cat, &m.z2}) {
    place_or_reshape(ws, *t, half);
  }
  place_or_reshape(ws, m.aff1_cat, Shape{4 * c, h2, w2});
  for (Tensor* t : {&m.quarter_a, &m.quarter_b, &m.quarter_t, &m.f2, &m.scm1_cat, &m.z4}) {
    place_or_reshape(ws, *t, quarter);
  }

  m.scm2.prepare(h2, w2, m.scm2_t0, m.scm2_t1, m.scm2_t2, ws);
  m.scm1.prepare(h4, w4, m.scm1_t0, m.scm1_t1, m.scm1_t2, ws);
  m.feat_extract0.prepare(Shape{3, h, w});
  m.feat_extract1.prepare(full);
  m.feat_extract2.prepare(half);
  m.feat_extract3.prepare(quarter);
  m.feat_extract4.prepare(half);
  m.feat_extract5.prepare(full);
  for (int l = 0; l < 3; ++l) {
    m.encoder[l].prepare(Shape{c << l, h >> l, w >> l});
    m.decoder[l].prepare(Shape{c << (2 - l), h >> (2 - l), w >> (2 - l)});
  }
  m.fam2_merge.prepare(half);
  m.fam1_merge.prepare(quarter);
  m.aff0_conv0_full.prepare(full);
  m.aff0_conv0_half.prepare(half);
  m.aff0_conv0_quarter.prepare(quarter);
  m.aff0_conv1.prepare(full);
  m.aff1_conv0_half.prepare(Shape{3 * c, h2, w2});
  m.aff1_conv0_quarter.prepare(quarter);
  m.aff1_conv1.prepare(half);
  m.convs_out0.prepare(quarter);
  m.convs0.prepare(Shape{4 * c, h2, w2});
  m.convs1.prepare(Shape{2 * c, h, w});
}

void Fdd::forward(ConstTensorView x, Tensor& f5, Tensor& f3, ThreadPool& pool, Trace* trace) const {
  const Impl& m = *impl_;
  if (x.rank() != 3 || x.dim(0) != 3 || x.dim(1) != m.h || x.dim(2) != m.w) {
    throw Error("Fdd", "input " + x.shape().str() + " but prepared for [3, " + std::to_string(m.h) +
                           ", " + std::to_string(m.w) + "]");
  }
  const int64_t c = kBase;
  f5.reshape(Shape{3, m.h, m.w});
  f3.reshape(Shape{3, m.h / 4, m.w / 4});

  // 1-2. Image pyramid straight into the SCM inputs, then the SCMs.
  const TensorView x2 = channels(m.scm2_cat, 0, 3);  // [3,H/2,W/2]
  const TensorView x4 = channels(m.scm1_cat, 0, 3);  // [3,H/4,W/4]
  resize_nearest_down(x, 2, x2, pool);
  resize_nearest_down(x2, 2, x4, pool);
  m.scm2.forward(m.scm2_cat, m.scm2_t0, m.scm2_t1, m.scm2_t2, m.z2, pool);  // [4,H/2,W/2]
  m.scm1.forward(m.scm1_cat, m.scm1_t0, m.scm1_t1, m.scm1_t2, m.z4, pool);  // [8,H/4,W/4]

  // 3. F0 = res1 in full_maps' channels [0, c); Encoder.0's scratch in the three pairs after it.
  const TensorView res1 = channels(m.full_maps, 0, c);  // [2,H,W]
  const TensorView enc_a = channels(m.full_maps, c, c), enc_t = channels(m.full_maps, 2 * c, c),
                   enc_b = channels(m.full_maps, 3 * c, c);
  m.feat_extract0.forward(x, enc_a, pool);
  m.encoder[0].forward(enc_a, enc_t, enc_b, res1, pool);
  if (trace) trace_put(trace, "fdd.F0", res1);

  // 4. F1 = res2 = Encoder.1(FAM2(fe.1(res1), z2)), written into AFF.1's input.
  const TensorView res2 = channels(m.aff1_cat, c, 2 * c);  // [4,H/2,W/2]
  m.feat_extract1.forward(res1, m.half_a, pool);
  multiply(m.half_a, m.z2, m.half_t, pool);
  m.fam2_merge.forward_add(m.half_t, m.half_a, m.half_b, pool);
  m.encoder[1].forward(m.half_b, m.half_t, m.half_a, res2, pool);
  if (trace) trace_put(trace, "fdd.F1", res2);

  // 5. F2 = Encoder.2(FAM1(fe.2(res2), z4)).
  m.feat_extract2.forward(res2, m.quarter_a, pool);
  multiply(m.quarter_a, m.z4, m.quarter_t, pool);
  m.fam1_merge.forward_add(m.quarter_t, m.quarter_a, m.quarter_b, pool);
  m.encoder[2].forward(m.quarter_b, m.quarter_t, m.quarter_a, m.f2, pool);  // [8,H/4,W/4]
  if (trace) trace_put(trace, "fdd.F2", m.f2);

  // 6. The AFFs' 1×1 parts over the lower resolutions (half_b is free until step 9, quarter_a
  // and quarter_t until step 8).
  const TensorView aff0_low = channels(m.half_b, 0, c);  // W·res2 + up(W·F2) of AFF.0 [2,H/2]
  const TensorView aff0_f2 = channels(m.quarter_t, 0, c);
  m.aff0_conv0_quarter.forward(m.f2, aff0_f2, pool);
  m.aff0_conv0_half.forward(res2, aff0_low, pool);
  add_nearest_up(aff0_f2, 2, Act::kNone, aff0_low, pool);
  const TensorView aff1_f2 = channels(m.quarter_a, 0, 2 * c);  // W·F2 of AFF.1 [4,H/4]
  m.aff1_conv0_quarter.forward(m.f2, aff1_f2, pool);
  resize_nearest_down(res1, 2, channels(m.aff1_cat, 0, c), pool);

  // 7. AFFs, each writing the second half of its decoder level's Convs input. Once AFF.1's 1×1
  // has read aff1_cat [½res1, res2], its channels [0, 4c) are Convs.0's input.
  const TensorView dec1_cat = m.aff1_cat.view();  // [ReLU(fe.3ᵀ), res2']
  m.aff1_conv0_half.forward(channels(m.aff1_cat, 0, 3 * c), m.half_t.view(), pool);
  add_nearest_up(aff1_f2, 2, Act::kReLU, m.half_t, pool);
  m.aff1_conv1.forward(m.half_t, channels(dec1_cat, 2 * c, 2 * c), pool);  // res2'
  // AFF.0's 1×1 into full_maps' channels [c, 2c), then res1' into [3c, 4c): Convs.1's input is
  // [2c, 4c) = [ReLU(fe.4ᵀ), res1'].
  const TensorView aff0_t = channels(m.full_maps, c, c);
  const TensorView dec2_cat = channels(m.full_maps, 2 * c, 2 * c);
  m.aff0_conv0_full.forward(res1, aff0_t, pool);
  add_nearest_up(aff0_low, 2, Act::kReLU, aff0_t, pool);
  m.aff0_conv1.forward(aff0_t, channels(dec2_cat, c, c), pool);  // res1'

  // 8. Decoder.0 and the structure prior F3.
  m.decoder[0].forward(m.f2, m.quarter_t, m.quarter_a, m.quarter_b, pool);
  m.convs_out0.forward_add(m.quarter_b, x4, f3, pool);
  if (trace) trace_put(trace, "fdd.F3", f3);
  m.feat_extract3.forward(m.quarter_b, channels(dec1_cat, 0, 2 * c), pool);

  // 9. Half-resolution decoder level (ConvsOut.1 / F4 is training-only).
  m.convs0.forward(dec1_cat, m.half_a.view(), pool);
  m.decoder[1].forward(m.half_a, m.half_t, m.half_b, m.half_a, pool);
  m.feat_extract4.forward(m.half_a, channels(dec2_cat, 0, c), pool);

  // 10. Full-resolution decoder level and the restored image F5: Decoder.2's maps in full_maps'
  // channels [0, 3c) (res1 and AFF.0's 1×1 are dead; Convs.1 reads [2c, 4c) before dec_b is
  // written).
  const TensorView dec_a = channels(m.full_maps, 0, c), dec_t = channels(m.full_maps, c, c),
                   dec_b = channels(m.full_maps, 2 * c, c);
  m.convs1.forward(dec2_cat, dec_a, pool);
  m.decoder[2].forward(dec_a, dec_t, dec_b, dec_a, pool);
  m.feat_extract5.forward_add(dec_a, x, f5, pool);
  if (trace) trace_put(trace, "fdd.F5", f5);
}

}  // namespace jfd3
