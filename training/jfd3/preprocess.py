"""Camera frame -> model input, as the C++ Detector does it (DESIGN.md "Input sizes").

8-bit frames are scaled by 1/255 (as trained, jfd3_spec.md §5 item 24); 16-bit frames are
stretched between two percentiles to [0, 1] (IR sensors put the scene in a narrow band of the
16-bit range). Grey frames are replicated to 3 channels. Frames whose H and W are multiples of 32
run natively; others are resized to the nearest multiples of 32 ("stretch", like DEIM) and the
boxes are scaled back.
"""
from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np
import torch


def normalise(frame: np.ndarray, low_pct: float = 1.0, high_pct: float = 99.9) -> np.ndarray:
    """uint8 / uint16 frame [H,W] or [H,W,3] -> float32 in [0,1], same layout."""
    if frame.size == 0:
        raise ValueError("empty frame")
    if frame.dtype == np.uint8:
        return frame.astype(np.float32) / 255.0
    if frame.dtype == np.uint16:
        # Nearest-rank percentiles, k = round(q·(n−1)), as the C++ Preprocessor computes them.
        flat = frame.reshape(-1)
        k = [int(np.floor(p / 100.0 * (flat.size - 1) + 0.5)) for p in (low_pct, high_pct)]
        lo, hi = (float(v) for v in np.partition(flat, k)[k])
        span = max(hi - lo, 1.0)
        return np.clip((frame.astype(np.float32) - lo) / span, 0.0, 1.0)
    raise ValueError(f"unsupported pixel type {frame.dtype}: expected uint8 or uint16")


def native_size(h: int, w: int) -> Tuple[int, int]:
    """The model input size for an h×w frame: itself if a multiple of 32, else the nearest."""
    return max(32, int(round(h / 32)) * 32), max(32, int(round(w / 32)) * 32)


def to_model_input(frame: np.ndarray, size: Tuple[int, int] | None = None) -> torch.Tensor:
    """Frame (grey or BGR, 8/16-bit) -> [1,3,H,W] float tensor (RGB order)."""
    img = normalise(frame)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]  # OpenCV's BGR -> the model's RGB
    else:
        raise ValueError(f"unsupported frame shape {frame.shape}: expected [H,W] or [H,W,3]")
    if not np.isfinite(img).all():
        raise ValueError("frame contains NaN or Inf")
    target = size or native_size(*img.shape[:2])
    if tuple(img.shape[:2]) != tuple(target):
        img = cv2.resize(np.ascontiguousarray(img), (target[1], target[0]),
                         interpolation=cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))[None]
