// COCO detection JSON: ground truth (images, annotations, categories) and results (a list of
// {image_id, category_id, bbox, score}), read with validation that names the file and the record.
//
// Records are numbered from 0 in the order of their array ("annotations record 17"); boxes are
// COCO [x, y, w, h] in pixels of an image spanning [0, width] x [0, height].
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace jfd3 {
namespace data {

struct CocoImage {
  int64_t id = 0;
  std::string file_name;  // "" when the record has none
  int width = 0;          // 0 when the record has none
  int height = 0;
  nlohmann::json record;  // the whole record, for attributes such as "blur_level"
};

struct CocoAnnotation {
  int64_t id = 0;
  int64_t image_id = 0;
  int64_t category_id = 0;
  double x = 0, y = 0, w = 0, h = 0;  // bbox
  double area = 0;                    // GT: the "area" field, w*h when absent; results: always w*h
  bool iscrowd = false;               // GT only
  double score = 1.0;                 // results only
};

struct CocoCategory {
  int64_t id = 0;
  std::string name;
  std::string supercategory;
};

struct CocoDataset {
  std::string path;  // where it was read from (for messages)
  nlohmann::json info;
  std::vector<CocoImage> images;
  std::vector<CocoAnnotation> annotations;
  std::vector<CocoCategory> categories;

  // Index of the image / category with this id, or -1.
  int64_t image_index(int64_t image_id) const;
  int64_t category_index(int64_t category_id) const;
  // Rebuilds the id -> index maps; call after editing images or categories by hand.
  void reindex();

 private:
  std::map<int64_t, size_t> image_by_id_;
  std::map<int64_t, size_t> category_by_id_;
};

// Reads COCO ground truth. Checks: top level is an object with arrays "images", "categories"
// (and "annotations", which may be absent = none); ids are unique integers; every annotation
// names a known image and category; bbox is 4 finite numbers with w, h >= 0; "area", when
// present, is finite and >= 0; "iscrowd" is 0/1/true/false. An annotation without "id" gets
// its record number + 1. Throws jfd3::Error(path, "annotations record 17 (id 5): ...").
CocoDataset read_coco_gt(const std::string& path);
// The same checks on an already parsed document; `where` names it in messages.
CocoDataset parse_coco_gt(const nlohmann::json& doc, const std::string& where);

// Reads COCO results against `gt`: a JSON array of records (or an object whose "annotations"
// array holds them) with image_id, category_id, bbox and score. Every image_id must be an image
// of `gt`; bbox and score must be finite, w, h >= 0. Records whose category is not a category of
// `gt` are dropped, as pycocotools ignores them; `dropped_unknown_category` (if given) gets their
// count. Ids are assigned as record number + 1, area = w*h (as pycocotools' loadRes does).
std::vector<CocoAnnotation> read_coco_results(const std::string& path, const CocoDataset& gt,
                                              size_t* dropped_unknown_category = nullptr);
std::vector<CocoAnnotation> parse_coco_results(const nlohmann::json& doc, const std::string& where,
                                               const CocoDataset& gt,
                                               size_t* dropped_unknown_category = nullptr);

// COCO results that reproduce the ground truth: one record per non-crowd annotation, score 1.
nlohmann::json gt_as_results(const CocoDataset& gt);

// A ground truth document (images keep their whole record; annotations are written with id,
// image_id, category_id, bbox, area, iscrowd).
nlohmann::json to_json(const CocoDataset& dataset);

}  // namespace data
}  // namespace jfd3
