"""A tiny jfd3_blur-shaped dataset (blurred/, sharp/, annotations.json) of synthetic IR-like frames:
warm blobs on a noisy gradient, motion-blurred copies. For tests and the smoke config only."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np

CATEGORIES = [{"id": 1, "name": "drone"}, {"id": 2, "name": "bird"}, {"id": 3, "name": "airplane"},
              {"id": 4, "name": "helicopter"}]


def make_synthetic_dataset(out: str, num_frames: int = 8, size=(128, 160), seed: int = 0) -> str:
    """Writes num_frames pairs under `out`; returns `out`. Frame i has (i % 3) targets (so some are negatives)."""
    rng = np.random.default_rng(seed)
    h, w = size
    os.makedirs(os.path.join(out, "blurred"), exist_ok=True)
    os.makedirs(os.path.join(out, "sharp"), exist_ok=True)
    images, anns = [], []
    for i in range(num_frames):
        yy, xx = np.mgrid[0:h, 0:w]
        frame = 60 + 40 * yy / h + rng.normal(0, 3, (h, w))
        boxes = []
        for k in range(i % 3):
            bw, bh = rng.integers(8, 24), rng.integers(6, 18)
            x, y = rng.integers(0, w - bw), rng.integers(0, h - bh)
            cx, cy = x + bw / 2, y + bh / 2
            frame += 120 * np.exp(-(((xx - cx) / (bw / 3)) ** 2 + ((yy - cy) / (bh / 3)) ** 2))
            boxes.append(([float(x), float(y), float(bw), float(bh)], int(rng.integers(1, 5))))
        sharp = np.clip(frame, 0, 255).astype(np.uint8)
        length = int(rng.integers(3, 15))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2, :] = 1.0 / length
        blurred = cv2.filter2D(sharp, -1, kernel, borderType=cv2.BORDER_REFLECT_101)
        name = f"synthetic_{i:06d}"
        cv2.imwrite(os.path.join(out, "sharp", name + ".png"), sharp)
        cv2.imwrite(os.path.join(out, "blurred", name + ".png"), blurred)
        images.append({"id": i + 1, "file_name": f"blurred/{name}.png", "width": w, "height": h,
                       "sharp_file": f"sharp/{name}.png", "copy": 0, "blur_level": "moderate", "psnr": 21.0,
                       "kernel": {"length": float(length), "angle_deg": 0.0, "width": length, "height": 1}})
        for bbox, cat in boxes:
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": cat, "bbox": bbox,
                         "area": bbox[2] * bbox[3], "iscrowd": 0})
    with open(os.path.join(out, "annotations.json"), "w") as f:
        json.dump({"images": images, "annotations": anns, "categories": CATEGORIES}, f)
    return out
