// Composition of the JFD3 graph; see include/jfd3/model.h.
#include "jfd3/model.h"

#include <chrono>
#include <nlohmann/json.hpp>

#include "jfd3/error.h"
#include "jfd3/modules/dfine_decoder.h"
#include "jfd3/modules/fdd.h"
#include "jfd3/modules/fsgm.h"
#include "jfd3/modules/hgnetv2.h"
#include "jfd3/modules/hybrid_encoder.h"
#include "jfd3/safetensors.h"
#include "jfd3/weights.h"

namespace jfd3 {
namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

nlohmann::json meta_json(const SafetensorsFile& f, const std::string& key) {
  const auto it = f.metadata().find(key);
  if (it == f.metadata().end()) throw Error(f.origin(), "metadata has no '" + key + "'");
  try {
    return nlohmann::json::parse(it->second);
  } catch (const nlohmann::json::exception&) {
    throw Error(f.origin(), "metadata '" + key + "' is not JSON: " + it->second);
  }
}

ModelInfo read_info(const SafetensorsFile& f) {
  ModelInfo info;
  info.path = f.origin();
  const auto& meta = f.metadata();
  const auto get = [&](const std::string& key) -> std::string {
    const auto it = meta.find(key);
    if (it == meta.end())
      throw Error(f.origin(), "metadata has no '" + key + "': not a jfd3 model");
    return it->second;
  };
  if (get("format") != "jfd3") {
    throw Error(f.origin(), "metadata format is '" + get("format") + "', expected 'jfd3'");
  }
  info.arch = get("arch");
  if (info.arch != "jfd3-n" && info.arch != "jfd3-n-fdd" && info.arch != "deim-n") {
    throw Error(f.origin(),
                "unknown arch '" + info.arch + "' (expected jfd3-n, jfd3-n-fdd or deim-n)");
  }
  try {
    info.num_classes = std::stoll(get("num_classes"));
  } catch (const std::logic_error&) {
    throw Error(f.origin(), "metadata num_classes is not an integer");
  }
  const nlohmann::json names = meta_json(f, "class_names");
  if (!names.is_array() || static_cast<int64_t>(names.size()) != info.num_classes) {
    throw Error(f.origin(), "metadata class_names must list num_classes names");
  }
  for (const auto& n : names) {
    if (!n.is_string()) throw Error(f.origin(), "metadata class_names must be a list of strings");
    info.class_names.push_back(n.get<std::string>());
  }
  const nlohmann::json size = meta_json(f, "input_size");
  if (size.is_array() && size.size() == 2) {
    if (!size[0].is_number_integer() || !size[1].is_number_integer()) {
      throw Error(f.origin(), "metadata input_size must be [H, W] with integer H and W");
    }
    info.input_h = size[0].get<int64_t>();
    info.input_w = size[1].get<int64_t>();
  }
  const std::string act = meta.count("activation") ? meta.at("activation") : "silu";
  if (act == "silu") {
    info.activation = Act::kSiLU;
  } else if (act == "relu") {
    info.activation = Act::kReLU;
  } else {
    throw Error(f.origin(), "metadata activation '" + act + "' is neither silu nor relu");
  }
  if (meta.count("hpf")) {
    const nlohmann::json hpf = meta_json(f, "hpf");
    if (!hpf.is_object() || (hpf.contains("mode") && !hpf["mode"].is_string())) {
      throw Error(f.origin(), "metadata hpf must be a JSON object with a string \"mode\"");
    }
    info.hpf_mode = hpf.value("mode", "hard");
    if (info.hpf_mode != "hard") {
      throw Error(f.origin(), "hpf mode '" + info.hpf_mode +
                                  "' is not supported by the engine "
                                  "(only the official hard mask)");
    }
  }
  info.trained_on = meta.count("trained_on") ? meta.at("trained_on") : "";
  for (const std::string& name : f.names()) info.num_parameters += f.find(name)->numel();
  return info;
}

}  // namespace

struct Jfd3Model::Impl {
  ModelInfo info;
  bool use_fdd = false, use_guide = false;
  Fdd fdd;
  HgnetStem stem;
  Fsgm fsgm;
  HgnetStages stages;
  HybridEncoder encoder;
  DfineDecoder decoder;
  int64_t h = 0, w = 0;
  // Scratch between modules, sized in prepare().
  Tensor f5, f3, stem_out, guided, c4, c5, p4, p5, logits, boxes;
  // The modules' own per-frame scratch, shared between them (workspace.h).
  Workspace ws;
};

Jfd3Model::Jfd3Model() : impl_(std::make_unique<Impl>()) {}
Jfd3Model::~Jfd3Model() = default;
Jfd3Model::Jfd3Model(Jfd3Model&&) noexcept = default;
Jfd3Model& Jfd3Model::operator=(Jfd3Model&&) noexcept = default;

Jfd3Model Jfd3Model::load(const std::string& path, Precision precision) {
  if (!precision_supported(precision)) {
    throw Error("Jfd3Model", precision_unsupported_reason(precision) + " (use fp32)");
  }
  const SafetensorsFile file = SafetensorsFile::load(path);
  Jfd3Model model;
  Impl& m = *model.impl_;
  m.info = read_info(file);
  m.use_fdd = m.info.arch != "deim-n";
  m.use_guide = m.info.arch == "jfd3-n";
  // The N-size encoder is what this engine implements (spec §5 item 21).
  file.require("encoder.input_proj.0.conv.weight", {128, 512, 1, 1});
  file.require("encoder.input_proj.1.conv.weight", {128, 1024, 1, 1});
  file.require("decoder.dec_score_head.2.weight", {m.info.num_classes, 128});
  const Weights root(file, "", precision);
  if (m.use_fdd) m.fdd.load(root.sub("deblur"));
  m.stem.load(root.sub("backbone.stem"));
  if (m.use_guide) m.fsgm.load(root.sub("backbone"));
  m.stages.load(root.sub("backbone"));
  m.encoder.load(root.sub("encoder"));
  m.decoder.load(root.sub("decoder"), m.info.activation);
  return model;
}

const ModelInfo& Jfd3Model::info() const { return impl_->info; }
int64_t Jfd3Model::prepared_h() const { return impl_->h; }
int64_t Jfd3Model::prepared_w() const { return impl_->w; }
int64_t Jfd3Model::num_queries() const { return impl_->decoder.num_queries(); }
const Tensor& Jfd3Model::logits() const { return impl_->logits; }
const Tensor& Jfd3Model::boxes() const { return impl_->boxes; }

void Jfd3Model::prepare(int64_t h, int64_t w) {
  if (h <= 0 || w <= 0 || h % 32 != 0 || w % 32 != 0) {
    throw Error("Jfd3Model", "input " + std::to_string(h) + "x" + std::to_string(w) +
                                 ": H and W must be positive multiples of 32");
  }
  Impl& m = *impl_;
  if (m.h == h && m.w == w) return;
  m.ws.reset();
  m.h = m.w = 0;  // until every module is prepared and the workspace committed
  if (m.use_fdd) {
    m.ws.next_module();
    m.fdd.prepare(h, w, &m.ws);
    m.f5.reshape(Shape{3, h, w});
    m.f3.reshape(Shape{3, h / 4, w / 4});
  }
  m.ws.next_module();
  m.stem.prepare(h, w, &m.ws);
  m.stem_out.reshape(Shape{16, h / 4, w / 4});
  if (m.use_guide) {
    m.ws.next_module();
    m.fsgm.prepare(h / 4, w / 4, &m.ws);
    m.guided.reshape(Shape{16, h / 4, w / 4});
  }
  m.ws.next_module();
  m.stages.prepare(h / 4, w / 4, &m.ws);
  m.c4.reshape(Shape{512, h / 16, w / 16});
  m.c5.reshape(Shape{1024, h / 32, w / 32});
  m.encoder.prepare(h / 16, w / 16, h / 32, w / 32);
  m.p4.reshape(Shape{128, h / 16, w / 16});
  m.p5.reshape(Shape{128, h / 32, w / 32});
  m.decoder.prepare(h / 16, w / 16, h / 32, w / 32);
  m.logits.reshape(Shape{m.decoder.num_queries(), m.info.num_classes});
  m.boxes.reshape(Shape{m.decoder.num_queries(), 4});
  m.ws.commit();
  m.h = h;
  m.w = w;
}

void Jfd3Model::forward(ConstTensorView x, ThreadPool& pool, StageTimes* times, Trace* trace) {
  Impl& m = *impl_;
  if (x.shape() != Shape{3, m.h, m.w}) {
    throw Error("Jfd3Model",
                "input " + x.shape().str() + " but prepared for " + Shape{3, m.h, m.w}.str());
  }
  StageTimes local;
  StageTimes& t = times ? *times : local;
  auto t0 = Clock::now();
  ConstTensorView backbone_in = x;
  if (m.use_fdd) {
    m.fdd.forward(x, m.f5, m.f3, pool, trace);
    backbone_in = m.f5;
  }
  t.fdd += ms_since(t0);

  t0 = Clock::now();
  m.stem.forward(backbone_in, m.stem_out, pool, trace);
  ConstTensorView stage_in = m.stem_out;
  if (m.use_guide) {
    m.fsgm.forward(m.stem_out, m.f3, m.guided, pool, trace);
    stage_in = m.guided;
  }
  t.stem_fsgm += ms_since(t0);

  t0 = Clock::now();
  m.stages.forward(stage_in, m.c4, m.c5, pool, trace);
  t.backbone += ms_since(t0);

  t0 = Clock::now();
  m.encoder.forward(m.c4, m.c5, m.p4, m.p5, pool, trace);
  t.encoder += ms_since(t0);

  t0 = Clock::now();
  m.decoder.forward(m.p4, m.p5, m.logits, m.boxes, pool, trace);
  t.decoder += ms_since(t0);
}

}  // namespace jfd3
