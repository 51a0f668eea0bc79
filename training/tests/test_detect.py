"""jfd3.detect's COCO and reference modes: the PyTorch side of the engine-vs-PyTorch comparison of
the shipped model (test/engine/test_shipped_model.cpp, models/README.md)."""
import json

import cv2
import numpy as np
import pytest
import torch

from jfd3 import detect
from jfd3.export import export_safetensors
from jfd3.models.jfd3 import JFD3


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    torch.manual_seed(0)
    model = JFD3(num_classes=2, num_queries=100).eval()
    path = tmp_path_factory.mktemp("detect") / "model.safetensors"
    export_safetensors(model, str(path), class_names=["drone", "bird"], input_size=(128, 160), trained_on="test")
    return str(path)


def test_fingerprint_is_fnv1a64(tmp_path):
    # Published FNV-1a 64 test vectors: "" and "a".
    empty, one = tmp_path / "empty", tmp_path / "a"
    empty.write_bytes(b"")
    one.write_bytes(b"a")
    assert detect.file_fingerprint(str(empty)) == "cbf29ce484222325"
    assert detect.file_fingerprint(str(one)) == "af63dc4c8601ec8c"


def test_coco_mode_writes_results_of_every_image_clipped_to_the_frame(model_path, tmp_path):
    rng = np.random.default_rng(0)
    images = []
    for i in range(2):
        frame = rng.integers(0, 255, (256, 320), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / f"f{i}.png"), frame)
        images.append({"id": 10 + i, "file_name": f"f{i}.png", "width": 320, "height": 256})
    gt = {"images": images, "annotations": [],
          "categories": [{"id": 1, "name": "drone"}, {"id": 2, "name": "bird"}]}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    out = tmp_path / "dt.json"
    assert detect.main(["--model", model_path, "--coco", str(tmp_path / "gt.json"), "--image-root",
                        str(tmp_path), "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert len(results) == 2 * detect.MAX_DETECTIONS
    assert {r["image_id"] for r in results} == {10, 11}
    assert {r["category_id"] for r in results} <= {1, 2}
    for r in results:
        x, y, w, h = r["bbox"]
        assert 0 <= x and 0 <= y and w >= 0 and h >= 0 and x + w <= 320 + 1e-3 and y + h <= 256 + 1e-3


def test_reference_mode_records_the_model_and_every_nth_frame(model_path, tmp_path):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 256))
    for i in range(7):
        writer.write(np.full((256, 320, 3), 20 * i, np.uint8))
    writer.release()
    ref_path = tmp_path / "ref.json"
    assert detect.main(["--model", model_path, "--video", str(video), "--video-step", "3",
                        "--reference-out", str(ref_path)]) == 0
    ref = json.loads(ref_path.read_text())
    assert ref["model_fnv1a64"] == detect.file_fingerprint(model_path)
    assert [f["frame"] for f in ref["frames"]] == [0, 3, 6]
    for f in ref["frames"]:
        assert (f["width"], f["height"]) == (320, 256)
        scores = [d["score"] for d in f["detections"]]
        assert scores == sorted(scores, reverse=True) and all(s >= ref["min_score"] for s in scores)


def test_missing_image_is_an_error(model_path, tmp_path):
    gt = {"images": [{"id": 1, "file_name": "nope.png", "width": 8, "height": 8}], "annotations": [],
          "categories": [{"id": 1, "name": "drone"}]}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    assert detect.main(["--model", model_path, "--coco", str(tmp_path / "gt.json"), "--image-root",
                        str(tmp_path), "--out", str(tmp_path / "dt.json")]) == 1


def test_coco_mode_keeps_only_the_classes_the_ground_truth_has(model_path, tmp_path):
    # As jfd3_detect: model classes are matched to categories by name, the others dropped after
    # the top 100, so a bird-only ground truth gets exactly the bird detections of the full run.
    frame = np.random.default_rng(1).integers(0, 255, (256, 320), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "f.png"), frame)
    image = [{"id": 5, "file_name": "f.png", "width": 320, "height": 256}]

    def run(categories, name):
        (tmp_path / f"{name}.json").write_text(json.dumps({"images": image, "annotations": [],
                                                           "categories": categories}))
        assert detect.main(["--model", model_path, "--coco", str(tmp_path / f"{name}.json"),
                            "--image-root", str(tmp_path), "--out", str(tmp_path / f"{name}_dt.json")]) == 0
        return json.loads((tmp_path / f"{name}_dt.json").read_text())

    both = run([{"id": 1, "name": "drone"}, {"id": 2, "name": "bird"}], "both")
    birds = run([{"id": 7, "name": "bird"}], "birds")
    assert len(both) == detect.MAX_DETECTIONS
    assert [r["score"] for r in birds] == [r["score"] for r in both if r["category_id"] == 2]
    assert {r["category_id"] for r in birds} <= {7}


def test_coco_mode_refuses_a_ground_truth_without_the_models_classes(model_path, tmp_path):
    cv2.imwrite(str(tmp_path / "f.png"), np.zeros((256, 320), np.uint8))
    gt = {"images": [{"id": 1, "file_name": "f.png", "width": 320, "height": 256}], "annotations": [],
          "categories": [{"id": 1, "name": "helicopter"}]}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    assert detect.main(["--model", model_path, "--coco", str(tmp_path / "gt.json"), "--image-root",
                        str(tmp_path), "--out", str(tmp_path / "dt.json")]) == 1


def test_unreadable_video_is_an_error(model_path, tmp_path):
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    assert detect.main(["--model", model_path, "--video", str(tmp_path / "bad.mp4"),
                        "--reference-out", str(tmp_path / "ref.json")]) == 1
    assert not (tmp_path / "ref.json").exists()
