#include "jfd3/data/coco.h"

#include <cmath>
#include <limits>
#include <set>

#include "jfd3/data/json_io.h"
#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace {

using nlohmann::json;

// "annotations record 17 (id 5)" / "record 17 (image_id 123)": the prefix of every record error.
std::string record_label(const std::string& array, size_t index, const json& record,
                         const char* key) {
  std::string label = array.empty() ? "record " : array + " record ";
  label += std::to_string(index);
  if (record.is_object() && record.contains(key)) {
    const json& id = record[key];
    label +=
        std::string(" (") + key + " " + (id.is_string() ? id.get<std::string>() : id.dump()) + ")";
  }
  return label;
}

const json& field(const json& record, const char* key) {
  static const json kNull;
  auto it = record.find(key);
  return it == record.end() ? kNull : *it;
}

// Reads bbox [x, y, w, h]: finite numbers, w and h not negative.
void read_bbox(const json& record, CocoAnnotation& a) {
  const json& bbox = field(record, "bbox");
  if (bbox.is_null()) throw Error("", "bbox is missing");
  if (!bbox.is_array() || bbox.size() != 4) {
    throw Error("", "bbox must be [x, y, w, h] (found " + bbox.dump() + ")");
  }
  a.x = json_number(bbox[0], "bbox x");
  a.y = json_number(bbox[1], "bbox y");
  a.w = json_number(bbox[2], "bbox width");
  a.h = json_number(bbox[3], "bbox height");
  if (a.w < 0) throw Error("", "bbox width is negative (" + bbox[2].dump() + ")");
  if (a.h < 0) throw Error("", "bbox height is negative (" + bbox[3].dump() + ")");
}

// An image's width or height: an integer from 0 to INT_MAX (a larger one must not wrap to a
// small int).
int image_dimension(const json& value, const char* what) {
  const int64_t v = json_integer(value, what);
  if (v < 0) throw Error("", "width/height is negative");
  if (v > std::numeric_limits<int>::max()) {
    throw Error("", std::string(what) + " " + std::to_string(v) + " is too large");
  }
  return static_cast<int>(v);
}

const json& array_member(const json& doc, const char* key, const std::string& where,
                         bool required) {
  static const json kEmpty = json::array();
  auto it = doc.find(key);
  if (it == doc.end()) {
    if (required) throw Error(where, std::string("no \"") + key + "\" array (not COCO format)");
    return kEmpty;
  }
  if (!it->is_array()) {
    throw Error(where,
                std::string("\"") + key + "\" must be an array (found " + it->type_name() + ")");
  }
  return *it;
}

}  // namespace

int64_t CocoDataset::image_index(int64_t image_id) const {
  auto it = image_by_id_.find(image_id);
  return it == image_by_id_.end() ? -1 : static_cast<int64_t>(it->second);
}

int64_t CocoDataset::category_index(int64_t category_id) const {
  auto it = category_by_id_.find(category_id);
  return it == category_by_id_.end() ? -1 : static_cast<int64_t>(it->second);
}

void CocoDataset::reindex() {
  image_by_id_.clear();
  category_by_id_.clear();
  for (size_t i = 0; i < images.size(); ++i) image_by_id_[images[i].id] = i;
  for (size_t i = 0; i < categories.size(); ++i) category_by_id_[categories[i].id] = i;
}

CocoDataset read_coco_gt(const std::string& path) {
  return parse_coco_gt(read_json_file(path), path);
}

CocoDataset parse_coco_gt(const json& doc, const std::string& where) {
  if (!doc.is_object()) {
    throw Error(where, std::string("expected a COCO object with \"images\", \"annotations\" and "
                                   "\"categories\" (found ") +
                           doc.type_name() + ")");
  }
  CocoDataset d;
  d.path = where;
  if (doc.contains("info")) d.info = doc["info"];

  std::set<int64_t> image_ids, category_ids;
  const json& images = array_member(doc, "images", where, true);
  d.images.reserve(images.size());
  for (size_t i = 0; i < images.size(); ++i) {
    const json& r = images[i];
    try {
      if (!r.is_object()) throw Error("", "not an object");
      CocoImage im;
      im.id = json_integer(field(r, "id"), "id");
      if (!image_ids.insert(im.id).second) throw Error("", "duplicate image id");
      if (r.contains("file_name")) {
        if (!r["file_name"].is_string()) throw Error("", "file_name is not a string");
        im.file_name = r["file_name"].get<std::string>();
      }
      if (r.contains("width")) im.width = image_dimension(r["width"], "width");
      if (r.contains("height")) im.height = image_dimension(r["height"], "height");
      if (im.width < 0 || im.height < 0) throw Error("", "width/height is negative");
      im.record = r;
      d.images.push_back(std::move(im));
    } catch (const Error& e) {
      throw Error(where, record_label("images", i, r, "id") + ": " + e.what());
    }
  }

  const json& categories = array_member(doc, "categories", where, true);
  for (size_t i = 0; i < categories.size(); ++i) {
    const json& r = categories[i];
    try {
      if (!r.is_object()) throw Error("", "not an object");
      CocoCategory c;
      c.id = json_integer(field(r, "id"), "id");
      if (!category_ids.insert(c.id).second) throw Error("", "duplicate category id");
      const json& name = field(r, "name");
      c.name = name.is_string() ? name.get<std::string>() : std::to_string(c.id);
      const json& super = field(r, "supercategory");
      if (super.is_string()) c.supercategory = super.get<std::string>();
      d.categories.push_back(c);
    } catch (const Error& e) {
      throw Error(where, record_label("categories", i, r, "id") + ": " + e.what());
    }
  }

  d.reindex();

  const json& annotations = array_member(doc, "annotations", where, false);
  d.annotations.reserve(annotations.size());
  for (size_t i = 0; i < annotations.size(); ++i) {
    const json& r = annotations[i];
    try {
      if (!r.is_object()) throw Error("", "not an object");
      CocoAnnotation a;
      a.id = r.contains("id") ? json_integer(r["id"], "id") : static_cast<int64_t>(i) + 1;
      a.image_id = json_integer(field(r, "image_id"), "image_id");
      if (d.image_index(a.image_id) < 0) {
        throw Error("", "image_id " + std::to_string(a.image_id) + " is not in \"images\"");
      }
      a.category_id = json_integer(field(r, "category_id"), "category_id");
      if (d.category_index(a.category_id) < 0) {
        throw Error("",
                    "category_id " + std::to_string(a.category_id) + " is not in \"categories\"");
      }
      read_bbox(r, a);
      a.area = a.w * a.h;
      if (r.contains("area")) {
        a.area = json_number(r["area"], "area");
        if (a.area < 0) throw Error("", "area is negative");
      }
      const json& crowd = field(r, "iscrowd");
      if (crowd.is_boolean()) {
        a.iscrowd = crowd.get<bool>();
      } else if (!crowd.is_null()) {
        const int64_t c = json_integer(crowd, "iscrowd");
        if (c != 0 && c != 1) throw Error("", "iscrowd must be 0 or 1");
        a.iscrowd = c == 1;
      }
      d.annotations.push_back(a);
    } catch (const Error& e) {
      throw Error(where, record_label("annotations", i, r, "id") + ": " + e.what());
    }
  }
  return d;
}

std::vector<CocoAnnotation> read_coco_results(const std::string& path, const CocoDataset& gt,
                                              size_t* dropped_unknown_category) {
  return parse_coco_results(read_json_file(path), path, gt, dropped_unknown_category);
}

std::vector<CocoAnnotation> parse_coco_results(const json& doc, const std::string& where,
                                               const CocoDataset& gt,
                                               size_t* dropped_unknown_category) {
  const json* records = &doc;
  if (doc.is_object() && doc.contains("annotations")) records = &doc["annotations"];
  if (!records->is_array()) {
    throw Error(where, std::string("expected a JSON array of detections {image_id, category_id, "
                                   "bbox, score} (found ") +
                           records->type_name() + ")");
  }
  std::vector<CocoAnnotation> out;
  out.reserve(records->size());
  size_t dropped = 0;
  for (size_t i = 0; i < records->size(); ++i) {
    const json& r = (*records)[i];
    try {
      if (!r.is_object()) throw Error("", "not an object");
      CocoAnnotation a;
      a.id = static_cast<int64_t>(i) + 1;
      a.image_id = json_integer(field(r, "image_id"), "image_id");
      if (gt.image_index(a.image_id) < 0) {
        throw Error("",
                    "image_id " + std::to_string(a.image_id) + " is not an image of " + gt.path);
      }
      a.category_id = json_integer(field(r, "category_id"), "category_id");
      read_bbox(r, a);
      a.area = a.w * a.h;
      a.score = json_number(field(r, "score"), "score");
      if (gt.category_index(a.category_id) < 0) {
        ++dropped;
        continue;
      }
      out.push_back(a);
    } catch (const Error& e) {
      throw Error(where, record_label("", i, r, "image_id") + ": " + e.what());
    }
  }
  if (dropped_unknown_category) *dropped_unknown_category = dropped;
  return out;
}

json gt_as_results(const CocoDataset& gt) {
  json out = json::array();
  for (const CocoAnnotation& a : gt.annotations) {
    if (a.iscrowd) continue;
    out.push_back({{"image_id", a.image_id},
                   {"category_id", a.category_id},
                   {"bbox", {a.x, a.y, a.w, a.h}},
                   {"score", 1.0}});
  }
  return out;
}

json to_json(const CocoDataset& dataset) {
  json doc;
  if (!dataset.info.is_null()) doc["info"] = dataset.info;
  json images = json::array();
  for (const CocoImage& im : dataset.images) {
    json r = im.record.is_object() ? im.record : json::object();
    r["id"] = im.id;
    if (!im.file_name.empty()) r["file_name"] = im.file_name;
    if (im.width > 0) r["width"] = im.width;
    if (im.height > 0) r["height"] = im.height;
    images.push_back(std::move(r));
  }
  json annotations = json::array();
  for (const CocoAnnotation& a : dataset.annotations) {
    annotations.push_back({{"id", a.id},
                           {"image_id", a.image_id},
                           {"category_id", a.category_id},
                           {"bbox", {a.x, a.y, a.w, a.h}},
                           {"area", a.area},
                           {"iscrowd", a.iscrowd ? 1 : 0}});
  }
  json categories = json::array();
  for (const CocoCategory& c : dataset.categories) {
    json r = {{"id", c.id}, {"name", c.name}};
    if (!c.supercategory.empty()) r["supercategory"] = c.supercategory;
    categories.push_back(std::move(r));
  }
  doc["images"] = std::move(images);
  doc["annotations"] = std::move(annotations);
  doc["categories"] = std::move(categories);
  return doc;
}

}  // namespace data
}  // namespace jfd3
