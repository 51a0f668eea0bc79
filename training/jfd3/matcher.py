"""Hungarian matcher and DEIM's union set (jfd3_spec.md §4.3).

Per image, the cost of pairing query q with ground truth g is

    C[q, g] = w_bbox·‖b̂_q − b_g‖₁ (cxcywh) + w_class·focal(p_q,c_g) + w_giou·(−GIoU(b̂_q, b_g))
    focal(p) = α(1−p)^γ(−ln(p+1e-8)) − (1−α)p^γ(−ln(1−p+1e-8)),   p = σ(logit) of the GT class

(α 0.25, γ 2, weights 2 / 5 / 2); NaN costs become 1; the assignment is scipy's
linear_sum_assignment. `union_indices` merges several matchings into the "go" set.
"""
from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from .util.box_ops import box_cxcywh_to_xyxy, generalized_box_iou

Indices = List[Tuple[Tensor, Tensor]]  # per image (query indices [K] int64, gt indices [K] int64)


def focal_class_cost(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """logits [Q, C], labels [G] -> [Q, G] focal classification cost on sigmoid scores."""
    p = torch.sigmoid(logits)[:, labels]  # [Q, G]
    pos = alpha * (1 - p) ** gamma * (-(p + 1e-8).log())
    neg = (1 - alpha) * p ** gamma * (-(1 - p + 1e-8).log())
    return pos - neg


class HungarianMatcher(nn.Module):
    def __init__(self, cost_class: float = 2.0, cost_bbox: float = 5.0, cost_giou: float = 2.0,
                 alpha: float = 0.25, gamma: float = 2.0) -> None:
        super().__init__()
        self.cost_class, self.cost_bbox, self.cost_giou = cost_class, cost_bbox, cost_giou
        self.alpha, self.gamma = alpha, gamma

    def cost_matrix(self, logits: Tensor, boxes: Tensor, tgt_labels: Tensor, tgt_boxes: Tensor) -> Tensor:
        """One image: logits [Q, C], boxes [Q, 4] cxcywh, tgt_labels [G], tgt_boxes [G, 4] -> [Q, G]."""
        c_class = focal_class_cost(logits.float(), tgt_labels, self.alpha, self.gamma)
        c_bbox = torch.cdist(boxes.float(), tgt_boxes.float(), p=1)
        c_giou = -generalized_box_iou(box_cxcywh_to_xyxy(boxes.float(), clamp_size=True),
                                     box_cxcywh_to_xyxy(tgt_boxes.float()))
        cost = self.cost_bbox * c_bbox + self.cost_class * c_class + self.cost_giou * c_giou
        return torch.nan_to_num(cost, nan=1.0)

    @torch.no_grad()
    def forward(self, outputs: Dict[str, Tensor], targets: Sequence[Dict[str, Tensor]]) -> Indices:
        """outputs: pred_logits [B, Q, C], pred_boxes [B, Q, 4]; targets: per image labels [G_i], boxes [G_i, 4].
        Returns per image (query idx, gt idx), sorted by query, min(Q, G_i) pairs each."""
        indices: Indices = []
        for b, t in enumerate(targets):
            n = len(t["labels"])
            if n == 0:
                empty = torch.zeros(0, dtype=torch.int64)
                indices.append((empty, empty.clone()))
                continue
            cost = self.cost_matrix(outputs["pred_logits"][b], outputs["pred_boxes"][b], t["labels"], t["boxes"])
            rows, cols = linear_sum_assignment(cost.cpu().numpy())
            indices.append((torch.as_tensor(rows, dtype=torch.int64), torch.as_tensor(cols, dtype=torch.int64)))
        return indices


def union_indices(matchings: Sequence[Indices]) -> Indices:
    """DEIM's "go" set: pool the (query, gt) pairs of several matchings, per image; each query keeps the
    gt it was paired with most often (ties: the lower gt index, from the sorted unique pairs)."""
    out: Indices = []
    for b in range(len(matchings[0])):
        q = torch.cat([m[b][0] for m in matchings])
        g = torch.cat([m[b][1] for m in matchings])
        if q.numel() == 0:
            out.append((q, g))
            continue
        pairs, counts = torch.unique(torch.stack([q, g], 1), dim=0, return_counts=True)  # sorted by (q, g)
        # Most frequent first; a stable sort keeps (q, g) order among equal counts.
        order = torch.sort(-counts, stable=True)[1]
        pairs = pairs[order]
        keep_q, keep_g, seen = [], [], set()
        for qq, gg in pairs.tolist():
            if qq not in seen:
                seen.add(qq)
                keep_q.append(qq)
                keep_g.append(gg)
        qt = torch.tensor(keep_q, dtype=torch.int64)
        gt = torch.tensor(keep_g, dtype=torch.int64)
        srt = torch.argsort(qt)
        out.append((qt[srt], gt[srt]))
    return out


def build_matcher(cfg: Dict[str, float]) -> HungarianMatcher:
    """The matcher from the config's "matcher" mapping (constructor argument names)."""
    return HungarianMatcher(**cfg)
