"""Contrastive denoising query groups for D-FINE / DEIM training (jfd3_spec.md §4.2).

From the ground truth of a batch, build `num_group` groups of noised queries; each group holds G_max
positive queries (GT boxes jittered by less than half their size, to be reconstructed) followed by G_max
negative ones (jittered by 1–2 half-sizes, to be rejected), padded to the largest image's GT count
G_max. These queries are prepended to the matching queries:

    query sequence = [denoising queries (2·G_max·num_group) ; matching queries (num_queries)]

and a self-attention mask keeps the matching queries from seeing any denoising query (they must not
learn from leaked GT) and each group from seeing the others.
"""
from typing import Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from ..util.box_ops import box_cxcywh_to_xyxy, box_xyxy_to_cxcywh, inverse_sigmoid

DenoisingGroup = Tuple[Optional[Tensor], Optional[Tensor], Optional[Tensor], Optional[Dict]]


def get_contrastive_denoising_training_group(
        targets: List[Dict[str, Tensor]], num_classes: int, num_queries: int, class_embed: nn.Embedding,
        num_denoising: int = 100, label_noise_ratio: float = 0.5, box_noise_scale: float = 1.0,
        generator: Optional[torch.Generator] = None) -> DenoisingGroup:
    """Build the denoising queries.

    targets: per image {"labels": [n_i] int64, "boxes": [n_i, 4] cxcywh normalised}.
    class_embed: Embedding(num_classes + 1, D) with padding index num_classes (padding -> zero vector).

    Returns (content [B, N_dn, D], ref_logits [B, N_dn, 4], attn_mask [N_dn+Q, N_dn+Q] bool (True =
    blocked), dn_meta) with N_dn = 2·G_max·num_group, or (None, None, None, None) when denoising is off.
    When no image has a GT, returns (None, None, None, dn_meta) with dn_num_split [0, Q], as upstream.
    dn_meta = {"dn_positive_idx": per image int64 [n_i·num_group] (positions of its positive queries in
    the dn sequence, group-major), "dn_num_group": int, "dn_num_split": [N_dn, Q]}.
    """
    if num_denoising <= 0:
        return None, None, None, None
    num_gts = [len(t["labels"]) for t in targets]
    device = targets[0]["labels"].device
    max_gt = max(num_gts)
    if max_gt == 0:
        return None, None, None, {"dn_positive_idx": None, "dn_num_group": 0, "dn_num_split": [0, num_queries]}

    num_group = max(1, num_denoising // max_gt)
    bs = len(num_gts)

    # Pad every image's GT to G_max; padded slots get the padding class (zero embedding).
    labels = torch.full([bs, max_gt], num_classes, dtype=torch.int64, device=device)  # [B, G]
    boxes = torch.zeros([bs, max_gt, 4], device=device)  # [B, G, 4] cxcywh
    pad_mask = torch.zeros([bs, max_gt], dtype=torch.bool, device=device)  # [B, G] True = real GT
    for i, n in enumerate(num_gts):
        if n > 0:
            labels[i, :n] = targets[i]["labels"].to(torch.int64)
            boxes[i, :n] = targets[i]["boxes"].to(boxes.dtype)
            pad_mask[i, :n] = True

    # Each group = G positives then G negatives, all copies of the same padded GT.
    labels = labels.tile([1, 2 * num_group])  # [B, N_dn]
    boxes = boxes.tile([1, 2 * num_group, 1])  # [B, N_dn, 4]
    pad_mask = pad_mask.tile([1, 2 * num_group])  # [B, N_dn]
    negative = torch.zeros([bs, 2 * max_gt, 1], device=device)  # [B, 2G, 1]
    negative[:, max_gt:] = 1
    negative = negative.tile([1, num_group, 1])  # [B, N_dn, 1], 1 = negative query
    positive = (1 - negative).squeeze(-1) * pad_mask  # [B, N_dn]
    # nonzero() walks row-major, so per image the indices come out group by group, as the dn matcher
    # (GT k of group g <-> position g·2G + k) expects.
    dn_positive_idx = torch.nonzero(positive)[:, 1]
    dn_positive_idx = list(torch.split(dn_positive_idx, [n * num_group for n in num_gts]))
    n_dn = int(max_gt * 2 * num_group)

    if label_noise_ratio > 0:
        # Half the ratio: the flipped label may be drawn equal to the true one (a no-op for C = 1).
        flip = torch.rand(labels.shape, device=device, generator=generator) < (label_noise_ratio * 0.5)
        new_labels = torch.randint(0, num_classes, labels.shape, device=device, generator=generator)
        labels = torch.where(flip & pad_mask, new_labels, labels)

    if box_noise_scale > 0:
        xyxy = box_cxcywh_to_xyxy(boxes)  # [B, N_dn, 4]
        half_wh = torch.tile(boxes[..., 2:] * 0.5, [1, 1, 2]) * box_noise_scale  # [B, N_dn, 4]
        sign = torch.randint(0, 2, boxes.shape, device=device, generator=generator).to(boxes.dtype) * 2.0 - 1.0
        part = torch.rand(boxes.shape, device=device, generator=generator)  # u in [0, 1)
        part = (part + 1.0) * negative + part * (1 - negative)  # negatives: u in [1, 2)
        xyxy = (xyxy + sign * part * half_wh).clamp(min=0.0, max=1.0)
        boxes = box_xyxy_to_cxcywh(xyxy)
        # Edges that crossed after clipping give negative w/h; flip the sign instead of dropping the query.
        boxes = torch.where(boxes < 0, -boxes, boxes)
    ref_logits = inverse_sigmoid(boxes)  # [B, N_dn, 4]

    content = class_embed(labels)  # [B, N_dn, D]

    size = n_dn + num_queries
    attn_mask = torch.zeros([size, size], dtype=torch.bool, device=device)
    attn_mask[n_dn:, :n_dn] = True  # matching queries never see the (GT-derived) denoising queries
    for g in range(num_group):
        start, end = 2 * max_gt * g, 2 * max_gt * (g + 1)
        attn_mask[start:end, :start] = True  # nor does a group see the groups before it ...
        attn_mask[start:end, end:n_dn] = True  # ... or after it

    dn_meta = {"dn_positive_idx": dn_positive_idx, "dn_num_group": num_group, "dn_num_split": [n_dn, num_queries]}
    return content, ref_logits, attn_mask, dn_meta
