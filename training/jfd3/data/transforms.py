"""Pair augmentation (jfd3_spec.md §4.6): every random draw is made once and applied to both the
blurred and the clear image of a pair, so their pixels stay in register.

A sample is a dict: blur [H, W] float32 in [0, 1], clear [H, W] float32 or None, boxes [N, 4] xyxy
pixels float32, labels [N] int64. `rng` is a numpy Generator.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import cv2
import numpy as np

Sample = Dict[str, object]


def _apply(sample: Sample, fn) -> None:
    """Apply the same pixel function to both images of the pair."""
    sample["blur"] = fn(sample["blur"])
    if sample.get("clear") is not None:
        sample["clear"] = fn(sample["clear"])


def _size(sample: Sample) -> Tuple[int, int]:
    return sample["blur"].shape[:2]


def sanitize(sample: Sample, min_size: float = 1.0) -> Sample:
    """Clip boxes to the image and drop those narrower or lower than `min_size` px (SanitizeBoxes)."""
    h, w = _size(sample)
    b = sample["boxes"].copy()
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
    keep = ((b[:, 2] - b[:, 0]) >= min_size) & ((b[:, 3] - b[:, 1]) >= min_size)
    sample["boxes"], sample["labels"] = b[keep], sample["labels"][keep]
    return sample


def hflip(sample: Sample, rng: np.random.Generator, p: float = 0.5) -> Sample:
    if rng.random() < p:
        w = _size(sample)[1]
        _apply(sample, lambda im: np.ascontiguousarray(im[:, ::-1]))
        b = sample["boxes"].copy()
        b[:, [0, 2]] = w - sample["boxes"][:, [2, 0]]
        sample["boxes"] = b
    return sample


def photometric(sample: Sample, rng: np.random.Generator, p: float = 0.5,
                brightness: Tuple[float, float] = (0.875, 1.125), contrast: Tuple[float, float] = (0.5, 1.5)) -> Sample:
    """Brightness and contrast (the grey-image part of RandomPhotometricDistort), each with prob p; the
    same affine map of the grey levels for both images (contrast pivots on the blurred image's mean)."""
    gain, offset = 1.0, 0.0
    if rng.random() < p:
        gain *= rng.uniform(*brightness)
    if rng.random() < p:
        c = rng.uniform(*contrast)
        mean = float(sample["blur"].mean()) * gain
        gain, offset = gain * c, (1 - c) * mean
    if gain != 1.0 or offset != 0.0:
        _apply(sample, lambda im: np.clip(im * gain + offset, 0.0, 1.0).astype(np.float32))
    return sample


def zoom_out(sample: Sample, rng: np.random.Generator, p: float = 0.5, side_range=(1.0, 4.0)) -> Sample:
    """RandomZoomOut: paste on a zero canvas r·H × r·W, r ~ U(side_range), at a random offset."""
    if rng.random() >= p:
        return sample
    h, w = _size(sample)
    r = rng.uniform(*side_range)
    ch, cw = int(h * r), int(w * r)
    top, left = int(rng.uniform(0, ch - h + 1e-9)), int(rng.uniform(0, cw - w + 1e-9))

    def paste(im):
        canvas = np.zeros((ch, cw), np.float32)
        canvas[top:top + h, left:left + w] = im
        return canvas
    _apply(sample, paste)
    sample["boxes"] = sample["boxes"] + np.array([left, top, left, top], np.float32)
    return sample


def _iou_with(boxes: np.ndarray, rect: Sequence[float]) -> np.ndarray:
    x1 = np.maximum(boxes[:, 0], rect[0]); y1 = np.maximum(boxes[:, 1], rect[1])
    x2 = np.minimum(boxes[:, 2], rect[2]); y2 = np.minimum(boxes[:, 3], rect[3])
    inter = (x2 - x1).clip(0) * (y2 - y1).clip(0)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    rect_area = (rect[2] - rect[0]) * (rect[3] - rect[1])
    return inter / np.maximum(area + rect_area - inter, 1e-9)


def _crop(sample: Sample, left: int, top: int, right: int, bottom: int, keep: Optional[np.ndarray] = None) -> Sample:
    _apply(sample, lambda im: np.ascontiguousarray(im[top:bottom, left:right]))
    b, lab = sample["boxes"], sample["labels"]
    if keep is not None:
        b, lab = b[keep], lab[keep]
    sample["boxes"] = b - np.array([left, top, left, top], np.float32)
    sample["labels"] = lab
    return sanitize(sample)


def iou_crop(sample: Sample, rng: np.random.Generator, p: float = 0.8, min_scale: float = 0.3,
             max_scale: float = 1.0, aspect=(0.5, 2.0), trials: int = 40,
             options=(0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)) -> Sample:
    """RandomIoUCrop (SSD sampler, torchvision defaults): pick a min-IoU option (1.0 = leave as is), then
    up to `trials` random crops whose size is U(min_scale, max_scale) of each side, aspect in range,
    containing at least one box centre, with IoU ≥ option against some box. Frames without boxes get a
    plain random crop of the same law."""
    if rng.random() >= p:
        return sample
    h, w = _size(sample)
    boxes = sample["boxes"]
    for _ in range(10):  # torchvision loops until success; bounded here
        min_iou = options[int(rng.integers(len(options)))]
        if min_iou >= 1.0:
            return sample
        for _ in range(trials):
            r = min_scale + (max_scale - min_scale) * rng.random(2)
            nw, nh = int(w * r[0]), int(h * r[1])
            if nh == 0 or not (aspect[0] <= nw / nh <= aspect[1]):
                continue
            r = rng.random(2)
            left, top = int((w - nw) * r[0]), int((h - nh) * r[1])
            right, bottom = left + nw, top + nh
            if left == right or top == bottom:
                continue
            if len(boxes) == 0:
                return _crop(sample, left, top, right, bottom)
            cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
            inside = (left < cx) & (cx < right) & (top < cy) & (cy < bottom)
            if not inside.any():
                continue
            if _iou_with(boxes[inside], (left, top, right, bottom)).max() < min_iou:
                continue
            return _crop(sample, left, top, right, bottom, keep=inside)
    return sample


def affine(sample: Sample, rng: np.random.Generator, degrees: float = 10.0, translate: float = 0.1,
           scale=(0.5, 1.5)) -> Sample:
    """RandomAffine about the image centre, fill 0; boxes become the hull of their moved corners."""
    h, w = _size(sample)
    a = rng.uniform(-degrees, degrees)
    s = rng.uniform(*scale)
    tx, ty = rng.uniform(-translate, translate) * w, rng.uniform(-translate, translate) * h
    m = cv2.getRotationMatrix2D((w / 2, h / 2), a, s)
    m[:, 2] += (tx, ty)
    _apply(sample, lambda im: cv2.warpAffine(im, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=0))
    b = sample["boxes"]
    if len(b):
        corners = np.stack([b[:, [0, 1]], b[:, [2, 1]], b[:, [0, 3]], b[:, [2, 3]]], 1)  # [N, 4, 2]
        moved = corners @ m[:, :2].T + m[:, 2]
        sample["boxes"] = np.concatenate([moved.min(1), moved.max(1)], 1).astype(np.float32)
    return sanitize(sample)


def mosaic(samples: Sequence[Sample], rng: np.random.Generator, size: int = 320, **affine_kw) -> Sample:
    """Mosaic of 4 samples: each resized so its shorter side is `size`, pasted in the quadrants of a
    2·max_w × 2·max_h zero canvas, then RandomAffine (±10°, translate 0.1, scale 0.5–1.5)."""
    tiles = [resize(dict(s), size / min(_size(s))) for s in samples]
    mh = max(_size(t)[0] for t in tiles)
    mw = max(_size(t)[1] for t in tiles)
    has_clear = all(t.get("clear") is not None for t in tiles)
    out = {"blur": np.zeros((2 * mh, 2 * mw), np.float32),
           "clear": np.zeros((2 * mh, 2 * mw), np.float32) if has_clear else None}
    boxes, labels = [], []
    for t, (oy, ox) in zip(tiles, [(0, 0), (0, mw), (mh, 0), (mh, mw)]):
        th, tw = _size(t)
        out["blur"][oy:oy + th, ox:ox + tw] = t["blur"]
        if has_clear:
            out["clear"][oy:oy + th, ox:ox + tw] = t["clear"]
        boxes.append(t["boxes"] + np.array([ox, oy, ox, oy], np.float32))
        labels.append(t["labels"])
    out["boxes"] = np.concatenate(boxes).astype(np.float32).reshape(-1, 4)
    out["labels"] = np.concatenate(labels).astype(np.int64)
    return affine(out, rng, **affine_kw)


def resize(sample: Sample, factor_or_size) -> Sample:
    """Resize (stretch) to (H, W), or by a scalar factor; boxes scale with it."""
    h, w = _size(sample)
    if isinstance(factor_or_size, (int, float)):
        nh, nw = max(1, int(round(h * factor_or_size))), max(1, int(round(w * factor_or_size)))
    else:
        nh, nw = factor_or_size
    if (nh, nw) != (h, w):
        _apply(sample, lambda im: cv2.resize(im, (nw, nh), interpolation=cv2.INTER_LINEAR))
        sample["boxes"] = sample["boxes"] * np.array([nw / w, nh / h, nw / w, nh / h], np.float32)
    return sample


def target_crop(sample: Sample, rng: np.random.Generator, size: Tuple[int, int], p_target: float = 0.8) -> Sample:
    """A size[0] × size[1] window: with prob p_target one that contains a random target whole (centred
    on it if it is larger than the window), otherwise a uniformly placed one (mostly background).
    The training lever of perf_notes.md §0b: cost scales with pixels, small targets stay at full scale."""
    h, w = _size(sample)
    ch, cw = min(size[0], h), min(size[1], w)
    boxes = sample["boxes"]
    if len(boxes) and rng.random() < p_target:
        x1, y1, x2, y2 = boxes[int(rng.integers(len(boxes)))]

        def place(lo_edge, hi_edge, extent, limit):
            lo, hi = max(0.0, hi_edge - extent), min(lo_edge, limit - extent)
            if lo > hi:  # the target is larger than the window: centre on it
                return int(np.clip((lo_edge + hi_edge - extent) / 2, 0, limit - extent))
            return int(rng.uniform(lo, hi + 1e-9))
        left, top = place(x1, x2, cw, w), place(y1, y2, ch, h)
    else:
        left, top = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    return _crop(sample, left, top, left + cw, top + ch)


def mixup(blur, clear, targets, rng: np.random.Generator, p: float = 0.5, beta_range=(0.45, 0.55)):
    """Batch MixUp (collate): img = β·img + (1−β)·roll(img, 1) for both images, targets concatenated
    with their rolled partner's. blur/clear [B, 3, H, W] tensors; returns the new triple."""
    if rng.random() >= p or blur.shape[0] < 2:
        return blur, clear, targets
    beta = float(rng.uniform(*beta_range))
    blur = blur * beta + blur.roll(1, 0) * (1 - beta)
    if clear is not None:
        clear = clear * beta + clear.roll(1, 0) * (1 - beta)
    import torch
    rolled = targets[-1:] + targets[:-1]
    targets = [dict(t, labels=torch.cat([t["labels"], r["labels"]]), boxes=torch.cat([t["boxes"], r["boxes"]]))
               for t, r in zip(targets, rolled)]
    return blur, clear, targets


__all__ = ["sanitize", "hflip", "photometric", "zoom_out", "iou_crop", "affine", "mosaic", "resize",
           "target_crop", "mixup"]
