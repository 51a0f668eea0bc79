"""jfd3.operating_point on hand-made detections whose matches can be counted by eye."""
import json

import pytest

from jfd3 import operating_point as op

GT = {
    "categories": [{"id": 1, "name": "drone"}, {"id": 2, "name": "bird"}],
    "images": [{"id": 1}, {"id": 2}],
    "annotations": [
        {"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10]},
        {"image_id": 2, "category_id": 1, "bbox": [50, 50, 10, 10]},
        {"image_id": 2, "category_id": 2, "bbox": [0, 0, 10, 10]},
        {"image_id": 2, "category_id": 1, "bbox": [90, 90, 5, 5], "iscrowd": 1},
    ],
}
DT = [
    {"image_id": 1, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.9},    # found
    {"image_id": 1, "category_id": 1, "bbox": [1, 0, 10, 10], "score": 0.8},    # a repeat
    {"image_id": 2, "category_id": 1, "bbox": [52, 50, 10, 10], "score": 0.4},  # IoU 80/120: found
    {"image_id": 2, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.35},   # on the bird
    {"image_id": 2, "category_id": 2, "bbox": [0, 0, 10, 10], "score": 0.99},   # another class
]


def test_counts_at_thresholds():
    marks, n = op.match(GT, DT, "drone")
    assert n == 2  # the crowd box does not count
    assert [kind for _, kind in marks] == ["found", "repeat", "found", "other"]
    r = op.at_threshold(marks, n, 0.5)
    assert (r["found"], r["boxes"], r["false"], r["repeats"]) == (1, 2, 1, 1)
    r = op.at_threshold(marks, n, 0.3)
    assert (r["found"], r["boxes"], r["false"], r["repeats"]) == (2, 4, 2, 1)
    assert r["precision"] == 0.5 and r["recall"] == 1.0


def test_stricter_iou_loses_the_offset_box():
    marks, _ = op.match(GT, DT, "drone", iou=0.6)  # the offset box's IoU is 80/120 = 0.667
    assert [kind for _, kind in marks] == ["found", "repeat", "found", "other"]
    marks, _ = op.match(GT, DT, "drone", iou=0.7)
    assert [kind for _, kind in marks] == ["found", "repeat", "other", "other"]


def test_best_f1():
    marks, n = op.match(GT, DT, "drone")
    b = op.best_f1(marks, n)
    # 0.9: P 1, R 0.5, F1 0.667; 0.8: P 0.5, R 0.5; 0.4: P 0.667, R 1, F1 0.8; 0.35: F1 0.667
    assert b["threshold"] == 0.4
    assert b["f1"] == pytest.approx(0.8)


def test_unknown_category_and_cli(tmp_path, capsys):
    with pytest.raises(ValueError, match="no category named 'car'"):
        op.match(GT, DT, "car")
    gt, dt = tmp_path / "gt.json", tmp_path / "dt.json"
    gt.write_text(json.dumps(GT))
    dt.write_text(json.dumps(DT))
    assert op.main([str(gt), str(dt), "--thresholds", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "found 2 of 2, 4 boxes, 2 false (1 repeats of a found target" in out
    assert "best F1 0.800 at score >= 0.400" in out
