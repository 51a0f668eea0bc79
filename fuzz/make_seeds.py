#!/usr/bin/python3
"""Writes the seed corpora of fuzz/corpus/<target>/ (small, real-format files).

    /usr/bin/python3 fuzz/make_seeds.py        # rewrites the generated seeds

The seeds are committed; this script is how they were made, so that a format change can remake
them. Regression seeds (corpus/<target>/regression-*) are inputs that once found a bug
(docs/reliability.md lists them); those written here are rewritten, those saved from fuzzer
artifacts are left alone.
"""
import json
import os
import random
import struct

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
CORPUS = os.path.join(HERE, "corpus")


def write(target, name, data):
    folder = os.path.join(CORPUS, target)
    os.makedirs(folder, exist_ok=True)
    if isinstance(data, str):
        data = data.encode()
    with open(os.path.join(folder, name), "wb") as f:
        f.write(data)


def safetensors(tensors, metadata=None, pad=0):
    """tensors: [(name, dtype, shape, raw bytes)] -> file bytes (offsets in the given order)."""
    header, data = {}, b""
    for name, dtype, shape, raw in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    if metadata is not None:
        header["__metadata__"] = metadata
    text = json.dumps(header, separators=(",", ":")) + " " * pad
    return struct.pack("<Q", len(text)) + text.encode() + data


def structured(header, data=b""):
    """The '{'-form of fuzz_safetensors / fuzz_model_load: JSON header, NUL, data."""
    return json.dumps(header, separators=(",", ":")).encode() + (b"\0" + data if data else b"")


JFD3_META = {
    "format": "jfd3",
    "format_version": "1",
    "arch": "jfd3-n",
    "num_classes": "2",
    "class_names": json.dumps(["drone", "bird"]),
    "input_size": json.dumps([512, 640]),
    "activation": "silu",
    "hpf": json.dumps({"mode": "hard", "cutoff": 0.1}),
    "preprocess": json.dumps({"stretch": [1, 99.9]}),
    "trained_on": "fuzz seed",
}


def f32(values):
    return struct.pack("<%df" % len(values), *values)


def seeds_safetensors():
    t = "safetensors"
    write(t, "valid_two_tensors.safetensors",
          safetensors([("a.weight", "F32", [2, 3], f32([1, 2, 3, 4, 5, 6])),
                       ("a.bias", "F16", [4], struct.pack("<4H", 0x3C00, 0x0001, 0x7C00, 0xFE00))],
                      {"format": "jfd3"}))
    sizes = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
             "U8": 1, "BOOL": 1}
    rng = random.Random(8)
    write(t, "all_dtypes.safetensors",
          safetensors([(f"t.{d}", d, [3], bytes(rng.randrange(256) for _ in range(3 * n)))
                       for d, n in sizes.items()], pad=3))
    write(t, "empty_header.safetensors", safetensors([]))
    write(t, "zero_dims.safetensors",
          safetensors([("z", "F32", [0, 5], b""), ("s", "F32", [], f32([7]))]))
    valid = safetensors([("x", "F32", [4], f32([1, 2, 3, 4]))])
    write(t, "truncated.safetensors", valid[:-5])
    write(t, "structured_valid", structured(
        {"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
         "__metadata__": {"k": "v"}}, f32([0.5, -2])))
    write(t, "structured_overlap", structured(
        {"a": {"dtype": "U8", "shape": [4], "data_offsets": [0, 4]},
         "b": {"dtype": "U8", "shape": [4], "data_offsets": [2, 6]}}, bytes(8)))


def seeds_model_load():
    t = "model_load"
    proj = ("encoder.input_proj.0.conv.weight", "F32", [1, 1, 1, 1], f32([0]))
    write(t, "metadata_ok_wrong_shape.safetensors", safetensors([proj], JFD3_META))
    write(t, "structured_metadata_ok", structured({"__metadata__": JFD3_META}))
    for name, edit in [
        ("structured_bad_arch", {"arch": "yolo"}),
        ("structured_class_count", {"num_classes": "3"}),
        ("structured_hpf_soft", {"hpf": "{\"mode\": \"soft\"}"}),
        ("structured_relu_deim", {"arch": "deim-n", "activation": "relu"}),
        # Metadata of the right keys but the wrong JSON types: these escaped Jfd3Model::load as
        # nlohmann::json::type_error instead of a jfd3::Error naming the file.
        ("regression-class_names_not_strings", {"class_names": "[1, 2]"}),
        ("regression-input_size_strings", {"input_size": "[\"512\", \"640\"]"}),
        ("regression-hpf_not_object", {"hpf": "[\"hard\"]"}),
        ("regression-hpf_mode_number", {"hpf": "{\"mode\": 1}"}),
    ]:
        meta = dict(JFD3_META, **edit)
        write(t, name, structured({"__metadata__": meta}))
    write(t, "not_jfd3.safetensors", safetensors([proj], {"format": "other"}))


def seeds_coco():
    fixtures = os.path.join(REPO, "test", "fixtures", "eval")
    with open(os.path.join(fixtures, "gt.json")) as f:
        gt_text = f.read()
    gt = json.loads(gt_text)
    write("coco_gt", "fixture_gt.json", gt_text)
    crowd = json.loads(gt_text)
    crowd["annotations"].append({"image_id": 3, "category_id": 2, "bbox": [0, 0, 50, 50],
                                 "iscrowd": True})
    crowd["annotations"].append({"id": 9, "image_id": 1, "category_id": 1,
                                 "bbox": [100.5, 20.25, 3, 4], "iscrowd": 1, "area": 12})
    write("coco_gt", "crowd_and_no_area.json", json.dumps(crowd, indent=1))
    write("coco_gt", "no_annotations.json",
          json.dumps({"images": [{"id": 7, "file_name": "x.png"}], "categories": [{"id": 1}]}))
    write("coco_gt", "nan_area.json", gt_text.replace('"area": 100', '"area": NaN'))
    write("coco_gt", "infinity_bbox.json", gt_text.replace("[50, 50, 10, 10]", "[50, -Infinity, 10, 10]"))
    write("coco_gt", "duplicate_image_id.json", gt_text.replace('"id": 2, "file_name"', '"id": 1, "file_name"'))
    write("coco_gt", "string_ids.json", json.dumps(
        {"images": [{"id": "1"}], "categories": [{"id": 1.0, "name": "d"}], "annotations": []}))
    write("coco_gt", "not_an_object.json", "[1, 2, 3]")
    # A number beyond double's range: nlohmann's out_of_range.406 escaped read_json_file instead
    # of a jfd3::Error naming the file (the same for the three JSON targets).
    write("coco_gt", "regression-number_overflow.json", gt_text.replace('"area": 400', '"area": 1e400'))
    # Deep nesting: copying (CocoImage::record, "info") or printing (record labels) a value
    # recursed once per level and overflowed the stack (jfd3_eval: SIGSEGV at ~1M levels, under
    # ASan at 30k). read_json_file now refuses more than 256 levels.
    # An image width beyond int: static_cast<int> wrapped 4294967301 to 5, silently.
    write("coco_gt", "regression-width_wraps.json", json.dumps(
        {"images": [{"id": 1, "file_name": "a.png", "width": 4294967301, "height": 2}],
         "categories": [{"id": 1, "name": "drone"}]}))
    write("coco_gt", "regression-deep_nesting.json",
          '{"info": ' + "[" * 40000 + "]" * 40000 + ', "images": [], "categories": []}')
    for name in ("dt.json", "dt_nan.json", "dt_unknown_image.json", "malformed.json"):
        with open(os.path.join(fixtures, name)) as f:
            write("coco_results", name, f.read())
    write("coco_results", "empty.json", "[]")
    write("coco_results", "regression-number_overflow.json",
          '[{"image_id": 1, "category_id": 1, "bbox": [1e400, 10, 20, 20], "score": 0.9}]')
    write("coco_results", "regression-deep_nesting.json",
          '[{"image_id": ' + "[" * 40000 + "]" * 40000 + "}]")
    write("coco_results", "object_with_annotations.json", json.dumps({"annotations": [
        {"image_id": 4, "category_id": 1, "bbox": [10, 10, 30, 30], "score": 0.5},
        {"image_id": 4, "category_id": 2, "bbox": [121, 20, 60, 50], "score": 0.7},
        {"image_id": 1, "category_id": 9, "bbox": [1, 1, 1, 1], "score": 0.1}]}))
    write("coco_results", "infinite_score.json",
          '[{"image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20], "score": Infinity}]')
    many = [{"image_id": 1 + i % 4, "category_id": 1 + i % 2,
             "bbox": [i * 3 % 180, i * 7 % 140, 5 + i % 40, 5 + i % 30], "score": (i * 37 % 100) / 100}
            for i in range(120)]
    write("coco_results", "many_detections.json", json.dumps(many))


def seeds_blur_labels():
    t = "blur_labels"
    labels = {
        "categories": ["drone", "bird", "airplane", "helicopter"],
        "videos": [
            {"video": "a", "file": "videos/a.mp4", "video_class": "drone", "width": 320,
             "height": 256, "fps": 30, "num_frames": 3, "distance_bin": "close",
             "drone_type": "F450",
             "frames": [[[290.55, 72.95, 25.06, 16.15, 0]], [], [[1, 2, 3, 4, 1], [5, 6, 7, 8, 0]]]},
            {"video": "b", "file": "videos/b.mp4", "video_class": "bird", "distance_bin": "distant",
             "frames": [[[10, 10, 4, 3, 1]], [[11, 10, 4, 3, 1]]]},
        ],
    }
    write(t, "two_videos.json", json.dumps(labels, indent=1))
    bad = json.loads(json.dumps(labels))
    bad["videos"][1]["frames"][0][0][4] = 7
    write(t, "category_out_of_range.json", json.dumps(bad))
    write(t, "nan_box.json", json.dumps(labels).replace("25.06", "NaN"))
    write(t, "regression-number_overflow.json", json.dumps(labels).replace("25.06", "-2e308"))
    write(t, "regression-deep_nesting.json",
          json.dumps(labels).replace('"drone_type": "F450"', '"drone_type": ' + "[" * 40000 + "]" * 40000))
    missing = json.loads(json.dumps(labels))
    missing["videos"][0]["file"] = "videos/missing.mp4"
    write(t, "missing_video.json", json.dumps(missing))
    write(t, "object_categories.json", json.dumps(
        {"categories": [{"name": "drone"}], "videos": [{"video": "a", "file": "videos/a.mp4",
                                                        "frames": [[], [[0, 0, 1, 1, 0]]]}]}))
    write(t, "coco_source.json", json.dumps({
        "images": [{"id": 1, "file_name": "a.png", "width": 320, "height": 256},
                   {"id": 2, "file_name": "b.png"}],
        "annotations": [{"image_id": 1, "category_id": 1, "bbox": [1, 2, 3, 4]}],
        "categories": [{"id": 1, "name": "drone"}]}))


def seeds_binary():
    # FuzzedDataProvider targets: any bytes are a valid input; a few sizes and contents.
    rng = random.Random(20261212)
    for t in ("preprocess", "frame_conversion"):
        for n in (16, 200, 1500, 4000):
            write(t, f"random_{n}", bytes(rng.randrange(256) for _ in range(n)))
        write(t, "zeros_300", bytes(300))
        write(t, "ones_300", b"\xff" * 300)


if __name__ == "__main__":
    seeds_safetensors()
    seeds_model_load()
    seeds_coco()
    seeds_blur_labels()
    seeds_binary()
    for t in sorted(os.listdir(CORPUS)):
        print(f"{t}: {len(os.listdir(os.path.join(CORPUS, t)))} seeds")
