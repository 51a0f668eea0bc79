"""What a detector's user sees at a score threshold: for one class of a COCO ground truth and a COCO
results file (jfd3_detect --coco), the targets found, the boxes reported and those on no target at
each threshold, and the threshold of best F1. AP (jfd3_eval) is threshold-free; this is the number
behind a node's `score_threshold` (models/README.md, "Operating point").

Matching is COCO's at one IoU: per image, detections in descending score each take the unmatched
target of highest IoU ≥ `iou`. An unmatched detection is false, as in AP; those overlapping an
already found target by IoU ≥ `iou` are counted apart as repeats (what NMS removes).

    /usr/bin/python3 -m jfd3.operating_point GT.json DT.json [--category drone] [--iou 0.5]
        [--thresholds 0.2,0.3,0.4]
"""
from __future__ import annotations

import argparse
import json
from typing import Dict, List, Sequence, Tuple

import torch

from .util.box_ops import box_iou


def _xyxy(boxes: Sequence[Sequence[float]]) -> torch.Tensor:
    """COCO [x, y, w, h] boxes as an [N, 4] float64 xyxy tensor."""
    b = torch.tensor(boxes, dtype=torch.float64).reshape(-1, 4)
    return torch.cat([b[:, :2], b[:, :2] + b[:, 2:]], 1)


def match(gt: Dict, dets: List[Dict], category: str, iou: float = 0.5) -> Tuple[List[Tuple[float, str]], int]:
    """(score, kind) for every detection of `category`, best first, kind "found", "repeat" (false,
    on a target found by a better detection) or "other" (false); and the number of non-crowd
    targets of that category."""
    ids = [c["id"] for c in gt["categories"] if c["name"] == category]
    if not ids:
        raise ValueError(f"no category named {category!r} in the ground truth")
    cat = ids[0]
    targets: Dict[int, List[List[float]]] = {}
    for a in gt["annotations"]:
        if a["category_id"] == cat and not a.get("iscrowd", 0):
            targets.setdefault(a["image_id"], []).append(a["bbox"])
    by_image: Dict[int, List[Dict]] = {}
    for d in dets:
        if d["category_id"] == cat:
            by_image.setdefault(d["image_id"], []).append(d)
    marks: List[Tuple[float, str]] = []
    for image_id, ds in by_image.items():
        boxes = targets.get(image_id, [])
        used = [False] * len(boxes)
        ds = sorted(ds, key=lambda d: -d["score"])
        ious = box_iou(_xyxy([d["bbox"] for d in ds]), _xyxy(boxes))[0].tolist()  # [dets][targets]
        for d, row in zip(ds, ious):
            best, best_iou, repeat = -1, iou, False
            for i, v in enumerate(row):
                if not used[i] and v >= best_iou:
                    best, best_iou = i, v
                repeat |= used[i] and v >= iou
            if best >= 0:
                used[best] = True
            marks.append((float(d["score"]), "found" if best >= 0 else "repeat" if repeat else "other"))
    marks.sort(key=lambda m: -m[0])
    return marks, sum(len(v) for v in targets.values())


def at_threshold(marks: List[Tuple[float, str]], n_targets: int, threshold: float) -> Dict[str, float]:
    """Targets found, boxes, false boxes (and the repeats among them), precision and recall at
    score ≥ threshold."""
    kept = [kind for s, kind in marks if s >= threshold]
    found = kept.count("found")
    return {"threshold": threshold, "found": found, "boxes": len(kept), "false": len(kept) - found,
            "repeats": kept.count("repeat"),
            "precision": found / len(kept) if kept else 0.0,
            "recall": found / n_targets if n_targets else 0.0}


def best_f1(marks: List[Tuple[float, str]], n_targets: int) -> Dict[str, float]:
    """The threshold (a detection's score) of highest F1, with its precision and recall."""
    best = {"f1": 0.0, "threshold": 1.0, "precision": 0.0, "recall": 0.0}
    tp = 0
    for k, (score, kind) in enumerate(marks, 1):
        tp += kind == "found"
        if k < len(marks) and marks[k][0] == score:
            continue  # a threshold keeps every detection of its score
        p, r = tp / k, tp / n_targets if n_targets else 0.0
        f1 = 2 * p * r / (p + r) if p + r else 0.0
        if f1 > best["f1"]:
            best = {"f1": f1, "threshold": score, "precision": p, "recall": r}
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("gt")
    ap.add_argument("dt")
    ap.add_argument("--category", default="drone")
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--thresholds", default="0.2,0.3,0.4,0.5")
    a = ap.parse_args(argv)
    with open(a.gt) as f:
        gt = json.load(f)
    with open(a.dt) as f:
        dets = json.load(f)
    marks, n = match(gt, dets, a.category, a.iou)
    print(f"{a.category}: {n} targets, {len(marks)} detections, IoU {a.iou}")
    for t in (float(x) for x in a.thresholds.split(",")):
        r = at_threshold(marks, n, t)
        print(f"  score >= {t:.2f}: found {r['found']} of {n}, {r['boxes']} boxes, {r['false']} false "
              f"({r['repeats']} repeats of a found target; precision {r['precision']:.3f}, "
              f"recall {r['recall']:.3f})")
    b = best_f1(marks, n)
    print(f"  best F1 {b['f1']:.3f} at score >= {b['threshold']:.3f} "
          f"(precision {b['precision']:.3f}, recall {b['recall']:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
