"""Bounding-box conversions and overlap measures.

Box formats (all in the same unit, normalised [0, 1] or pixels):
  cxcywh: (centre x, centre y, width, height) — what the decoder predicts and the targets carry (spec §4.2);
  xyxy:   (x_min, y_min, x_max, y_max)        — what IoU/GIoU and the post-processor use (spec §2.7, §4.4).

`box_iou` and `generalized_box_iou` compare every box of one set with every box of another (pairwise
[N, M] matrices), as the Hungarian matcher and the DEIM losses expect.
"""
from typing import Tuple

import torch
from torch import Tensor


def box_cxcywh_to_xyxy(boxes: Tensor, clamp_size: bool = False) -> Tensor:
    """[..., 4] (cx, cy, w, h) -> [..., 4] (x1, y1, x2, y2).

    clamp_size: a negative width or height becomes 0 (a point box). The decoder's FDR boxes
    (distance2bbox) can come out inverted when the left and right distances overlap; the matcher
    and the box losses take them as empty boxes, as D-FINE does, instead of failing on them, and
    the post-processor reports them as zero-size boxes (the C++ engine does the same).
    """
    cx, cy, w, h = boxes.unbind(-1)
    if clamp_size:
        w, h = w.clamp(min=0.0), h.clamp(min=0.0)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def box_xyxy_to_cxcywh(boxes: Tensor) -> Tensor:
    """[..., 4] (x1, y1, x2, y2) -> [..., 4] (cx, cy, w, h)."""
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], dim=-1)


def box_area(boxes: Tensor) -> Tensor:
    """[N, 4] xyxy -> [N]. Degenerate boxes (x2 < x1) give a negative area; callers validate first."""
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def box_iou(boxes1: Tensor, boxes2: Tensor) -> Tuple[Tensor, Tensor]:
    """Pairwise IoU of xyxy boxes.

    boxes1: [N, 4], boxes2: [M, 4]. Returns (iou [N, M], union [N, M]); the union is returned too because
    generalized_box_iou needs it and the DEIM criterion unpacks `ious, _ = box_iou(...)`.
    """
    area1 = box_area(boxes1)  # [N]
    area2 = box_area(boxes2)  # [M]
    lt = torch.max(boxes1[:, None, :2], boxes2[None, :, :2])  # [N, M, 2]
    rb = torch.min(boxes1[:, None, 2:], boxes2[None, :, 2:])  # [N, M, 2]
    wh = (rb - lt).clamp(min=0)  # [N, M, 2]; no overlap -> 0, not negative
    inter = wh[..., 0] * wh[..., 1]  # [N, M]
    union = area1[:, None] + area2[None, :] - inter  # [N, M]
    return inter / union, union


def generalized_box_iou(boxes1: Tensor, boxes2: Tensor) -> Tensor:
    """Pairwise generalised IoU (Rezatofighi et al. 2019) of xyxy boxes: IoU − (|C| − |A∪B|)/|C|,
    C = smallest enclosing box. boxes1: [N, 4], boxes2: [M, 4] -> [N, M], values in [−1, 1].
    """
    # Degenerate boxes make the enclosing-area division produce inf/nan deep inside the loss; fail
    # here, where the cause is visible (a NaN box also fails this check).
    assert (boxes1[:, 2:] >= boxes1[:, :2]).all(), "boxes1 must be xyxy with x2 >= x1, y2 >= y1"
    assert (boxes2[:, 2:] >= boxes2[:, :2]).all(), "boxes2 must be xyxy with x2 >= x1, y2 >= y1"
    iou, union = box_iou(boxes1, boxes2)  # [N, M]
    lt = torch.min(boxes1[:, None, :2], boxes2[None, :, :2])  # [N, M, 2]
    rb = torch.max(boxes1[:, None, 2:], boxes2[None, :, 2:])  # [N, M, 2]
    wh = (rb - lt).clamp(min=0)  # [N, M, 2]
    enclosing = wh[..., 0] * wh[..., 1]  # [N, M]
    return iou - (enclosing - union) / enclosing


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """Box coordinates in [0, 1] -> logits, `ln(max(x, eps) / max(1 − x, eps))` after clipping x to [0, 1]
    (spec §2.6.3 `logit_eps`). The eps keeps coordinates at exactly 0 or 1 (clipped noisy boxes, §4.2)
    finite, so the refinement chain never sees ±inf."""
    x = x.clamp(min=0.0, max=1.0)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))
