// HGNetv2-B0 with LAB: the stem (jfd3_spec.md §2.2) and the four stages (§2.4).
//
// ConvBNAct(k, s, g) = LAB(ReLU(BN(conv(x)))) with pad (k−1)//2; LAB(y) = scale·y + bias (scalars).
// BN is folded into the conv at load; ReLU and LAB run in the conv's epilogue.
//
// Stem, D [3,H,W]:
//   a = stem1(D)                    3×3 s2, 3→16              [16,H/2,W/2]
//   b = stem2b(pad_rb(stem2a(pad_rb(a))))  2×2, 16→8→16       [16,H/2,W/2]
//   m = MaxPool(k2, s1)(pad_rb(a))  padded zeros take part    [16,H/2,W/2]
//   out = stem4(stem3([m, b]))      3×3 s2 32→16, 1×1 16→16   [16,H/4,W/4]
// pad_rb = one zero row at the bottom and one zero column at the right; the 2×2 convs express it as
// asymmetric conv padding, the pool reads the same padded view. [m, b] is one buffer that the pool
// and stem2b write into (pool first).
//
// Stages (in, mid, out, blocks, downsample, light, k):
//   0: 16→64,  mid 16,  1 block, no downsample, 3×3 layers        [64,  H/4,  W/4]
//   1: 64→256, mid 32,  1 block, downsample,    3×3 layers        [256, H/8,  W/8]
//   2: 256→512, mid 64, 2 blocks, downsample,   light 5×5 layers  [512, H/16, W/16] = C4
//   3: 512→1024, mid 128, 1 block, downsample,  light 5×5 layers  [1024, H/32, W/32] = C5
// downsample = depthwise 3×3 s2 ConvBN (no ReLU/LAB). HG_Block: y0 = input, y_{t+1} = layer_t(y_t)
// for t = 0..2, agg = aggregation.1(aggregation.0([y0, y1, y2, y3])) (1×1 ConvBNActs, cat → out/2 →
// out), output agg (+ input for blocks j ≥ 1). Light layer = conv1 1×1 ConvBN (no ReLU/LAB) then
// conv2 depthwise k×k ConvBNAct. Each block owns its concatenation buffer: its producer (the
// stage input copy, the downsample or the previous block's aggregation.1) writes y0 into the first
// channels and each layer writes its y into the next slice, so nothing is copied to concatenate.
#include "jfd3/modules/hgnetv2.h"

#include <algorithm>
#include <string>
#include <vector>

#include "jfd3/error.h"
#include "jfd3/kernels/conv.h"
#include "jfd3/kernels/elementwise.h"
#include "jfd3/kernels/pool.h"

namespace jfd3 {
namespace {

// ConvBNAct `<name>`: conv (no bias) + BN folded; ReLU + LAB in the epilogue when act.
Conv2d conv_bn_act(const Weights& w, const std::string& name, int64_t cout, int64_t cin, int k,
                   int stride, int groups, bool act, Conv2dParams params) {
  ConvWeights cw = load_conv(w, name + ".conv", {cout, cin / groups, k, k}, name + ".bn");
  Epilogue epi;
  if (act) {
    epi.act = Act::kReLU;
    epi.post_scale = w.scalar(name + ".lab.scale");
    epi.post_bias = w.scalar(name + ".lab.bias");
  }
  params.stride_h = params.stride_w = stride;
  params.groups = groups;
  return Conv2d(std::move(cw), params, epi);
}

Conv2d conv_bn_act(const Weights& w, const std::string& name, int64_t cout, int64_t cin, int k,
                   int stride = 1, int groups = 1, bool act = true) {
  return conv_bn_act(w, name, cout, cin, k, stride, groups, act, Conv2dParams::same((k - 1) / 2));
}

// "Zero-pad right/bottom by one, then a 2×2 conv with no padding".
Conv2dParams pad_right_bottom() {
  Conv2dParams p;
  p.pad_bottom = p.pad_right = 1;
  return p;
}

struct StageConfig {
  int64_t in, mid, out;
  int blocks;
  bool downsample, light;
  int k;
};
constexpr int kLayers = 3;  // layers per HG_Block in every B0 stage
const StageConfig kB0Stages[4] = {
    {16, 16, 64, 1, false, false, 3},
    {64, 32, 256, 1, true, false, 3},
    {256, 64, 512, 2, true, true, 5},
    {512, 128, 1024, 1, true, true, 5},
};

struct HgLayer {
  bool light = false;
  Conv2d conv;   // non-light: k×k ConvBNAct; light: conv2, the depthwise k×k ConvBNAct
  Conv2d conv1;  // light only: 1×1 ConvBN, no ReLU/LAB

  // out = layer(x); tmp is the light layer's [mid,h,w] scratch.
  void forward(ConstTensorView x, Tensor& tmp, TensorView out, ThreadPool& pool) const {
    if (light) {
      conv1.forward(x, tmp.view(), pool);
      conv.forward(tmp, out, pool);
    } else {
      conv.forward(x, out, pool);
    }
  }
};

struct HgBlock {
  int64_t in = 0, mid = 0, out = 0;
  bool residual = false;
  HgLayer layers[kLayers];
  Conv2d aggregation0, aggregation1;
  mutable Tensor cat;  // [in + 3·mid, h, w] = [y0, y1, y2, y3]; y0 written by the producer
  mutable Tensor light_tmp, agg_tmp;

  void load(const Weights& w, const std::string& name, const StageConfig& s, int64_t cin,
            bool res) {
    in = cin;
    mid = s.mid;
    out = s.out;
    residual = res;
    for (int t = 0; t < kLayers; ++t) {
      const std::string ln = name + ".layers." + std::to_string(t);
      const int64_t lin = t == 0 ? in : mid;
      HgLayer& l = layers[t];
      l.light = s.light;
      if (s.light) {
        l.conv1 = conv_bn_act(w, ln + ".conv1", mid, lin, 1, 1, 1, false);
        l.conv = conv_bn_act(w, ln + ".conv2", mid, mid, s.k, 1, static_cast<int>(mid));
      } else {
        l.conv = conv_bn_act(w, ln, mid, lin, s.k);
      }
    }
    const int64_t total = in + kLayers * mid;
    aggregation0 = conv_bn_act(w, name + ".aggregation.0", out / 2, total, 1);
    aggregation1 = conv_bn_act(w, name + ".aggregation.1", out, out / 2, 1);
  }

  void prepare(int64_t h, int64_t w, Workspace* ws) {
    place_or_reshape(ws, cat, Shape{in + kLayers * mid, h, w});
    place_or_reshape(ws, agg_tmp, Shape{out / 2, h, w});
    if (layers[0].light) place_or_reshape(ws, light_tmp, Shape{mid, h, w});
    for (int t = 0; t < kLayers; ++t) {
      const Shape lin{t == 0 ? in : mid, h, w};
      if (layers[t].light) {
        layers[t].conv1.prepare(lin);
        layers[t].conv.prepare(light_tmp.shape());
      } else {
        layers[t].conv.prepare(lin);
      }
    }
    aggregation0.prepare(cat.shape());
    aggregation1.prepare(agg_tmp.shape());
  }

  // The block input is already in cat[0, in); y [out,h,w].
  void forward(TensorView y, ThreadPool& pool) const {
    for (int t = 0; t < kLayers; ++t) {
      const TensorView src = t == 0 ? channels(cat, 0, in) : channels(cat, in + (t - 1) * mid, mid);
      layers[t].forward(src, light_tmp, channels(cat, in + t * mid, mid), pool);
    }
    aggregation0.forward(cat, agg_tmp.view(), pool);
    aggregation1.forward(agg_tmp, y, pool);
    if (residual) add_inplace(y, channels(cat, 0, in), pool);
  }
};

struct HgStage {
  StageConfig cfg{};
  Conv2d downsample;
  std::vector<HgBlock> blocks;

  // y [out,h',w'] = stage(x); x [in,h,w].
  void forward(ConstTensorView x, TensorView y, ThreadPool& pool) const {
    // The blocks' buffers are mutable scratch, so writable through this const stage.
    const TensorView y0 = channels(blocks.front().cat, 0, cfg.in);
    if (cfg.downsample) {
      downsample.forward(x, y0, pool);
    } else {
      // Stage 0's input belongs to the caller: the one copy of the backbone.
      std::copy(x.data(), x.data() + x.numel(), y0.data());
    }
    for (size_t j = 0; j < blocks.size(); ++j) {
      const bool last = j + 1 == blocks.size();
      const TensorView out = last ? y : channels(blocks[j + 1].cat, 0, cfg.out);
      blocks[j].forward(out, pool);
    }
  }
};

}  // namespace

// ---------------------------------------------------------------------------------------------
// Stem

struct HgnetStem::Impl {
  Conv2d stem1, stem2a, stem2b, stem3, stem4;
  MaxPool2dParams pool_params;
  bool loaded = false;
  int64_t h = 0, w = 0;
  mutable Tensor a;    // [16,H/2,W/2]  stem1
  mutable Tensor b;    // [8,H/2,W/2]   stem2a
  mutable Tensor cat;  // [32,H/2,W/2]  [pool, stem2b]
  mutable Tensor c;    // [16,H/4,W/4]  stem3
};

HgnetStem::HgnetStem() : impl_(std::make_unique<Impl>()) {}
HgnetStem::~HgnetStem() = default;
HgnetStem::HgnetStem(HgnetStem&&) noexcept = default;
HgnetStem& HgnetStem::operator=(HgnetStem&&) noexcept = default;

void HgnetStem::load(const Weights& w) {
  Impl& m = *impl_;
  m.stem1 = conv_bn_act(w, "stem1", 16, 3, 3, 2);
  m.stem2a = conv_bn_act(w, "stem2a", 8, 16, 2, 1, 1, true, pad_right_bottom());
  m.stem2b = conv_bn_act(w, "stem2b", 16, 8, 2, 1, 1, true, pad_right_bottom());
  m.stem3 = conv_bn_act(w, "stem3", 16, 32, 3, 2);
  m.stem4 = conv_bn_act(w, "stem4", 16, 16, 1);
  m.pool_params.kernel = 2;
  m.pool_params.stride = 1;
  m.pool_params.pad_bottom = m.pool_params.pad_right = 1;
  m.pool_params.ceil_mode = true;
  m.loaded = true;
  m.h = m.w = 0;
}

void HgnetStem::prepare(int64_t h, int64_t w, Workspace* ws) {
  Impl& m = *impl_;
  if (!m.loaded) throw Error("HgnetStem", "prepare() before load()");
  if (h <= 0 || w <= 0 || h % 32 != 0 || w % 32 != 0) {
    throw Error("HgnetStem", "input " + std::to_string(h) + "x" + std::to_string(w) +
                                 " must be a positive multiple of 32 in both dimensions");
  }
  m.h = h;
  m.w = w;
  m.stem1.prepare(Shape{3, h, w});
  place_or_reshape(ws, m.a, m.stem1.output_shape(Shape{3, h, w}));
  m.stem2a.prepare(m.a.shape());
  place_or_reshape(ws, m.b, m.stem2a.output_shape(m.a.shape()));
  m.stem2b.prepare(m.b.shape());
  place_or_reshape(ws, m.cat, Shape{32, m.a.dim(1), m.a.dim(2)});
  m.stem3.prepare(m.cat.shape());
  place_or_reshape(ws, m.c, m.stem3.output_shape(m.cat.shape()));
  m.stem4.prepare(m.c.shape());
}

void HgnetStem::forward(ConstTensorView x, Tensor& out, ThreadPool& pool, Trace* trace) const {
  const Impl& m = *impl_;
  if (x.rank() != 3 || x.dim(0) != 3 || x.dim(1) != m.h || x.dim(2) != m.w) {
    throw Error("HgnetStem", "input " + x.shape().str() + " but prepared for [3, " +
                                 std::to_string(m.h) + ", " + std::to_string(m.w) + "]");
  }
  m.stem1.forward(x, m.a.view(), pool);                         // [16,H/2,W/2]
  m.stem2a.forward(m.a, m.b.view(), pool);                      // [8,H/2,W/2]
  m.stem2b.forward(m.b, channels(m.cat, 16, 16), pool);         // [16,H/2,W/2]
  maxpool2d(m.a, m.pool_params, channels(m.cat, 0, 16), pool);  // [16,H/2,W/2]
  m.stem3.forward(m.cat, m.c.view(), pool);                     // [16,H/4,W/4]
  out.reshape(m.c.shape());
  m.stem4.forward(m.c, out.view(), pool);  // [16,H/4,W/4]
  if (trace) trace_put(trace, "backbone.stem", out);
}

// ---------------------------------------------------------------------------------------------
// Stages

struct HgnetStages::Impl {
  HgStage stages[4];
  bool loaded = false;
  int64_t h4 = 0, w4 = 0;
  mutable Tensor stage0, stage1;  // [64,H/4,W/4], [256,H/8,W/8]
};

HgnetStages::HgnetStages() : impl_(std::make_unique<Impl>()) {}
HgnetStages::~HgnetStages() = default;
HgnetStages::HgnetStages(HgnetStages&&) noexcept = default;
HgnetStages& HgnetStages::operator=(HgnetStages&&) noexcept = default;

void HgnetStages::load(const Weights& w) {
  Impl& m = *impl_;
  for (int i = 0; i < 4; ++i) {
    const StageConfig& s = kB0Stages[i];
    const std::string name = "stages." + std::to_string(i);
    HgStage& st = m.stages[i];
    st.cfg = s;
    if (s.downsample) {
      st.downsample =
          conv_bn_act(w, name + ".downsample", s.in, s.in, 3, 2, static_cast<int>(s.in), false);
    }
    st.blocks.clear();
    st.blocks.resize(s.blocks);
    for (int j = 0; j < s.blocks; ++j) {
      st.blocks[j].load(w, name + ".blocks." + std::to_string(j), s, j == 0 ? s.in : s.out, j != 0);
    }
  }
  m.loaded = true;
  m.h4 = m.w4 = 0;
}

void HgnetStages::prepare(int64_t h4, int64_t w4, Workspace* ws) {
  Impl& m = *impl_;
  if (!m.loaded) throw Error("HgnetStages", "prepare() before load()");
  if (h4 <= 0 || w4 <= 0 || h4 % 8 != 0 || w4 % 8 != 0) {
    throw Error("HgnetStages", "stage-0 input " + std::to_string(h4) + "x" + std::to_string(w4) +
                                   " must be a positive multiple of 8 (image a multiple of 32)");
  }
  m.h4 = h4;
  m.w4 = w4;
  Shape in{kB0Stages[0].in, h4, w4};
  for (int i = 0; i < 4; ++i) {
    HgStage& st = m.stages[i];
    if (st.cfg.downsample) {
      st.downsample.prepare(in);
      in = st.downsample.output_shape(in);
    }
    for (HgBlock& b : st.blocks) b.prepare(in[1], in[2], ws);
    in = Shape{st.cfg.out, in[1], in[2]};
    if (i == 0) place_or_reshape(ws, m.stage0, in);
    if (i == 1) place_or_reshape(ws, m.stage1, in);
  }
}

void HgnetStages::forward(ConstTensorView x, Tensor& c4, Tensor& c5, ThreadPool& pool,
                          Trace* trace) const {
  const Impl& m = *impl_;
  if (x.rank() != 3 || x.dim(0) != kB0Stages[0].in || x.dim(1) != m.h4 || x.dim(2) != m.w4) {
    throw Error("HgnetStages", "input " + x.shape().str() + " but prepared for [16, " +
                                   std::to_string(m.h4) + ", " + std::to_string(m.w4) + "]");
  }
  c4.reshape(Shape{kB0Stages[2].out, m.h4 / 4, m.w4 / 4});
  c5.reshape(Shape{kB0Stages[3].out, m.h4 / 8, m.w4 / 8});
  m.stages[0].forward(x, m.stage0.view(), pool);  // [64,H/4,W/4]
  if (trace) trace_put(trace, "backbone.stage0", m.stage0);
  m.stages[1].forward(m.stage0, m.stage1.view(), pool);  // [256,H/8,W/8]
  if (trace) trace_put(trace, "backbone.stage1", m.stage1);
  m.stages[2].forward(m.stage1, c4.view(), pool);  // C4 [512,H/16,W/16]
  if (trace) trace_put(trace, "backbone.C4", c4);
  m.stages[3].forward(c4, c5.view(), pool);  // C5 [1024,H/32,W/32]
  if (trace) trace_put(trace, "backbone.C5", c5);
}

}  // namespace jfd3
