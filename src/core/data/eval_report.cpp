#include "jfd3/data/eval_report.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <map>
#include <ostream>
#include <set>

#include "jfd3/data/json_io.h"
#include "jfd3/data/scr.h"
#include "jfd3/error.h"

namespace jfd3 {
namespace data {
using nlohmann::json;

namespace {

// Breakdown values in a reading order: the blur levels and distance bins by severity, the
// rest alphabetically.
int value_rank(const std::string& v) {
  static const char* const kOrder[] = {"extreme",    "severe", "moderate", "mild",
                                       "negligible", "close",  "medium",   "distant"};
  for (size_t i = 0; i < sizeof kOrder / sizeof kOrder[0]; ++i) {
    if (v == kOrder[i]) return static_cast<int>(i);
  }
  return 100;
}

bool value_before(const std::string& a, const std::string& b) {
  const int ra = value_rank(a), rb = value_rank(b);
  return ra != rb ? ra < rb : a < b;
}

// Image ids per value of `attribute`, in value_before order; `missing` counts images without it.
std::vector<std::pair<std::string, std::vector<int64_t>>> group_images(const CocoDataset& gt,
                                                                       const std::string& attribute,
                                                                       size_t* missing) {
  std::map<std::string, std::vector<int64_t>> groups;
  *missing = 0;
  for (const CocoImage& im : gt.images) {
    auto it = im.record.find(attribute);
    if (it == im.record.end() || it->is_null()) {
      ++*missing;
      continue;
    }
    groups[attribute_key(*it)].push_back(im.id);
  }
  if (groups.empty()) {
    throw Error(gt.path, "no image has the attribute \"" + attribute + "\" (for --by)");
  }
  std::vector<std::pair<std::string, std::vector<int64_t>>> out(groups.begin(), groups.end());
  std::stable_sort(out.begin(), out.end(),
                   [](const auto& a, const auto& b) { return value_before(a.first, b.first); });
  return out;
}

EvalGroup make_group(const CocoEvaluator& ev, const std::string& label,
                     const std::vector<int64_t>& ids, const std::map<int64_t, size_t>& gt_count,
                     const std::map<int64_t, size_t>& dt_count) {
  EvalGroup g;
  g.label = label;
  g.images = ids.size();
  for (int64_t id : ids) {
    auto a = gt_count.find(id);
    if (a != gt_count.end()) g.gt += a->second;
    auto b = dt_count.find(id);
    if (b != dt_count.end()) g.dt += b->second;
  }
  const CocoEvaluator::Accumulated acc = ev.accumulate(ids);
  g.all = summarize(acc, ev.params());
  for (int k = 0; k < acc.K; ++k) g.per_class.push_back(summarize(acc, ev.params(), k));
  g.pr50 = precision_curve(acc, 0);
  return g;
}

std::string cell(double v) {
  char buf[16];
  if (v < 0) return "     -";
  std::snprintf(buf, sizeof buf, "%6.3f", v);
  return buf;
}

void print_row(std::ostream& out, const std::string& name, const CocoMetrics& m, size_t images,
               size_t gt, size_t dt) {
  char head[64];
  std::snprintf(head, sizeof head, "%-22.22s", name.c_str());
  out << head << cell(m.AP50) << " " << cell(m.AR50) << " " << cell(m.AP) << " " << cell(m.AR100)
      << " |" << cell(m.AP75) << " " << cell(m.AR1) << " " << cell(m.AR10) << " "
      << cell(m.AP_small) << " " << cell(m.AP_medium) << " " << cell(m.AP_large) << " "
      << cell(m.AR_small) << " " << cell(m.AR_medium) << " " << cell(m.AR_large);
  if (images) {
    char counts[64];
    std::snprintf(counts, sizeof counts, " | %6zu %6zu %7zu", images, gt, dt);
    out << counts;
  }
  out << "\n";
}

void print_group(std::ostream& out, const EvalGroup& g, const std::vector<CocoCategory>& cats,
                 const std::string& indent) {
  print_row(out, indent + g.label, g.all, g.images, g.gt, g.dt);
  if (cats.size() < 2) return;
  for (size_t k = 0; k < cats.size(); ++k) {
    print_row(out, indent + "  " + cats[k].name, g.per_class[k], 0, 0, 0);
  }
}

json group_json(const EvalGroup& g, const std::vector<CocoCategory>& cats) {
  json all = to_json(g.all);
  all["images"] = g.images;
  all["gt"] = g.gt;
  all["dt"] = g.dt;
  json per_class = json::object();
  for (size_t k = 0; k < cats.size(); ++k) per_class[cats[k].name] = to_json(g.per_class[k]);
  return {{"all", all}, {"per_class", per_class}};
}

}  // namespace

std::string attribute_key(const json& value) {
  return value.is_string() ? value.get<std::string>() : value.dump();
}

EvalReport evaluate_report(const CocoDataset& gt, const std::vector<CocoAnnotation>& dt,
                           const std::vector<std::string>& by) {
  EvalReport report;
  report.categories = gt.categories;
  std::stable_sort(report.categories.begin(), report.categories.end(),
                   [](const CocoCategory& a, const CocoCategory& b) { return a.id < b.id; });
  const CocoEvaluator ev(gt, dt);
  report.recall_thresholds = ev.params().rec_thrs;

  std::map<int64_t, size_t> gt_count, dt_count;
  for (const CocoAnnotation& a : gt.annotations) {
    if (!a.iscrowd) ++gt_count[a.image_id];
  }
  for (const CocoAnnotation& a : dt) {
    if (gt.category_index(a.category_id) >= 0) ++dt_count[a.image_id];
  }
  std::vector<int64_t> all_ids;
  for (const CocoImage& im : gt.images) all_ids.push_back(im.id);
  report.overall = make_group(ev, "all", all_ids, gt_count, dt_count);

  for (const std::string& attribute : by) {
    EvalReport::Breakdown b;
    b.attribute = attribute;
    for (const auto& [value, ids] : group_images(gt, attribute, &b.missing)) {
      b.groups.push_back(make_group(ev, value, ids, gt_count, dt_count));
    }
    report.by.push_back(std::move(b));
  }
  return report;
}

json to_json(const CocoMetrics& m) {
  return {{"AP", m.AP},
          {"AP50", m.AP50},
          {"AP75", m.AP75},
          {"AP_small", m.AP_small},
          {"AP_medium", m.AP_medium},
          {"AP_large", m.AP_large},
          {"AR1", m.AR1},
          {"AR10", m.AR10},
          {"AR100", m.AR100},
          {"AR50", m.AR50},
          {"AR_small", m.AR_small},
          {"AR_medium", m.AR_medium},
          {"AR_large", m.AR_large}};
}

json to_json(const EvalReport& r) {
  json doc = group_json(r.overall, r.categories);
  doc["pr_curve_iou50"] = {{"recall", r.recall_thresholds}, {"precision", r.overall.pr50}};
  json by = json::object();
  for (const EvalReport::Breakdown& b : r.by) {
    json values = json::object();
    for (const EvalGroup& g : b.groups) {
      values[g.label] = group_json(g, r.categories);
      values[g.label]["pr_curve_iou50"] = {{"precision", g.pr50}};
    }
    by[b.attribute] = values;
  }
  doc["by"] = by;
  doc["definitions"] =
      "pycocotools COCOeval bbox: IoU .50:.05:.95, 101-point interpolated precision, maxDets "
      "1/10/100, areas all/small [0,32^2]/medium [32^2,96^2]/large [96^2,1e10]; all = mean over "
      "categories with GT; -1 = undefined; AR = AR100; AR50 = recall at IoU .5, maxDets 100";
  return doc;
}

void print_report(std::ostream& out, const EvalReport& r) {
  out << "                        AP50   AR50     AP     AR |  AP75    AR1   AR10    APs    APm"
         "    APl    ARs    ARm    ARl | images     gt    dets\n";
  print_group(out, r.overall, r.categories, "");
  for (const EvalReport::Breakdown& b : r.by) {
    out << "by " << b.attribute;
    if (b.missing) out << " (" << b.missing << " images without it are left out)";
    out << ":\n";
    for (const EvalGroup& g : b.groups) print_group(out, g, r.categories, "  ");
  }
  out << "AP = AP@[.5:.95], AR = AR@100 (IoU .5:.95), AR50 = recall at IoU .5 (100 dets); "
         "- = undefined (no ground truth)\n";
}

std::vector<PrCurve> report_curves(const EvalReport& r) {
  std::vector<PrCurve> curves;
  char label[96];
  auto add = [&](const std::string& name, const std::vector<double>& pr, double ap50) {
    std::snprintf(label, sizeof label, "%s  (AP50 %s)", name.c_str(),
                  ap50 < 0 ? "-" : cell(ap50).c_str() + 1);
    curves.push_back({label, r.recall_thresholds, pr});
  };
  add("all", r.overall.pr50, r.overall.all.AP50);
  if (!r.by.empty()) {
    for (const EvalGroup& g : r.by.front().groups) add(g.label, g.pr50, g.all.AP50);
  }
  return curves;
}

json scr_report(const CocoDataset& gt, const ScrOptions& opt) {
  const std::string root = opt.image_root.empty() ? parent_folder(gt.path) : opt.image_root;
  std::vector<std::string> by = opt.by;
  if (by.empty()) {
    for (const CocoImage& im : gt.images) {
      if (im.record.contains("blur_level")) {
        by.push_back("blur_level");
        break;
      }
    }
  }
  std::map<int64_t, std::vector<const CocoAnnotation*>> boxes;
  for (const CocoAnnotation& a : gt.annotations) {
    if (!a.iscrowd) boxes[a.image_id].push_back(&a);
  }

  struct Mean {
    double sum = 0;
    size_t valid = 0, undefined = 0;
    void add(const ScrResult& s) {
      if (s.valid) {
        sum += s.scr;
        ++valid;
      } else {
        ++undefined;
      }
    }
    json to_json() const {
      return {{"mean", valid ? json(sum / static_cast<double>(valid)) : json(nullptr)},
              {"boxes", valid},
              {"undefined", undefined}};
    }
  };
  struct Acc {
    size_t images = 0, boxes = 0;
    Mean blurred, sharp, feature;
  };
  Acc overall;
  std::map<std::string, std::map<std::string, Acc>> grouped;
  bool any_sharp = false, any_feature = !opt.feature_root.empty();

  const auto start = std::chrono::steady_clock::now();
  size_t done = 0;
  for (size_t i = 0; i < gt.images.size(); ++i) {
    const CocoImage& im = gt.images[i];
    const std::string where =
        gt.path + ": images record " + std::to_string(i) + " (id " + std::to_string(im.id) + ")";
    const auto bit = boxes.find(im.id);
    std::vector<Acc*> accs = {&overall};
    for (const std::string& attribute : by) {
      auto v = im.record.find(attribute);
      if (v != im.record.end() && !v->is_null())
        accs.push_back(&grouped[attribute][attribute_key(*v)]);
    }
    for (Acc* a : accs) ++a->images;
    if (bit == boxes.end()) continue;
    if (im.file_name.empty()) throw Error(where, "no file_name");
    cv::Mat image, sharp, feature;
    try {
      image = read_image(join_path(root, im.file_name));
      if (im.record.contains("sharp_file") && im.record["sharp_file"].is_string()) {
        sharp = read_image(join_path(root, im.record["sharp_file"].get<std::string>()));
        any_sharp = true;
      }
      if (!opt.feature_root.empty()) {
        const std::filesystem::path p(im.file_name);
        feature = read_npy_map(
            join_path(opt.feature_root, (p.parent_path() / p.stem()).string() + ".npy"));
      }
    } catch (const Error& e) {
      throw Error(where, e.what());
    }
    const double sx = feature.empty() ? 1.0 : feature.cols / static_cast<double>(image.cols);
    const double sy = feature.empty() ? 1.0 : feature.rows / static_cast<double>(image.rows);
    for (const CocoAnnotation* a : bit->second) {
      const ScrResult b = signal_to_clutter(image, a->x, a->y, a->w, a->h, opt.margin);
      ScrResult s, f;
      if (!sharp.empty()) s = signal_to_clutter(sharp, a->x, a->y, a->w, a->h, opt.margin);
      if (!feature.empty()) {
        f = signal_to_clutter(feature, a->x * sx, a->y * sy, a->w * sx, a->h * sy,
                              opt.margin * (sx + sy) / 2);
      }
      for (Acc* acc : accs) {
        ++acc->boxes;
        acc->blurred.add(b);
        if (!sharp.empty()) acc->sharp.add(s);
        if (!feature.empty()) acc->feature.add(f);
      }
    }
    ++done;
    if (opt.progress_every > 0 && done % static_cast<size_t>(opt.progress_every) == 0) {
      const double t =
          std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      std::fprintf(stderr, "[jfd3_eval] SCR: %zu images with boxes, %.0f images/s\n", done,
                   done / std::max(t, 1e-9));
    }
  }

  auto acc_json = [&](const Acc& a) {
    json j = {{"images", a.images}, {"boxes", a.boxes}, {"blurred", a.blurred.to_json()}};
    if (any_sharp) j["sharp"] = a.sharp.to_json();
    if (any_feature) j["feature"] = a.feature.to_json();
    return j;
  };
  json doc = {{"margin", opt.margin},
              {"definition",
               "SCR = |mu_t - mu_b| / sigma_b; target = pixels with centres in the box, "
               "background = the box grown by margin on each side minus the box"},
              {"all", acc_json(overall)}};
  json by_j = json::object();
  for (const std::string& attribute : by) {
    std::vector<std::string> keys;
    for (const auto& [k, v] : grouped[attribute]) keys.push_back(k);
    std::stable_sort(keys.begin(), keys.end(), value_before);
    json values = json::object();
    for (const std::string& k : keys) values[k] = acc_json(grouped[attribute][k]);
    by_j[attribute] = values;
  }
  doc["by"] = by_j;
  doc["value_order"] = json::object();
  for (const std::string& attribute : by) {
    std::vector<std::string> keys;
    for (const auto& [k, v] : grouped[attribute]) keys.push_back(k);
    std::stable_sort(keys.begin(), keys.end(), value_before);
    doc["value_order"][attribute] = keys;
  }
  return doc;
}

void print_scr_report(std::ostream& out, const json& r) {
  const bool sharp = r["all"].contains("sharp"), feature = r["all"].contains("feature");
  auto mean = [](const json& m) {
    char buf[32];
    if (m["mean"].is_null()) return std::string("       -");
    std::snprintf(buf, sizeof buf, "%8.3f", m["mean"].get<double>());
    return std::string(buf);
  };
  auto row = [&](const std::string& name, const json& a) {
    char head[64];
    std::snprintf(head, sizeof head, "%-22.22s %7zu %7zu", name.c_str(), a["images"].get<size_t>(),
                  a["boxes"].get<size_t>());
    out << head << mean(a["blurred"]);
    if (sharp) out << mean(a["sharp"]);
    if (feature) out << mean(a["feature"]);
    out << "   (undefined: " << a["blurred"]["undefined"].get<size_t>() << ")\n";
  };
  out << "mean SCR, margin " << r["margin"].get<double>() << " px\n";
  out << "                        images   boxes blurred";
  if (sharp) out << "   sharp";
  if (feature) out << " feature";
  out << "\n";
  row("all", r["all"]);
  for (auto it = r["by"].begin(); it != r["by"].end(); ++it) {
    out << "by " << it.key() << ":\n";
    for (const json& k : r["value_order"][it.key()]) {
      row("  " + k.get<std::string>(), it.value()[k.get<std::string>()]);
    }
  }
}

}  // namespace data
}  // namespace jfd3
