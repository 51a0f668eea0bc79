"""Blurred/sharp pairs made by jfd3_blur (docs/data_and_eval.md) as a detection dataset.

A jfd3_blur folder holds blurred/*.png, sharp/*.png and annotations.json (COCO; each image record
names its blurred file and its "sharp_file"; boxes [x, y, w, h] pixels; categories drone, bird,
airplane, helicopter). One item = one blurred copy + its sharp frame + boxes.

Output of a training item: blur [3, H, W], clear [3, H, W] (or None for single-branch training),
target {"labels" [N] int64 (0-based, in the order of the file's categories sorted by id),
"boxes" [N, 4] cxcywh normalised, "image_id", "orig_size" [2] (W, H)}.

Augmentation policy (jfd3_spec.md §4.6, epochs given as fractions of the run so that the DEIM policy
epochs [4, 78, 148] of 160 scale to any schedule): before `policy[0]` and after `policy[2]` only flip
+ resize; in between photometric distortion, and with prob `mosaic_p` Mosaic (until `policy[1]`),
otherwise ZoomOut + IoUCrop; MixUp in the collate function until `policy[1]`.
"""
from __future__ import annotations

import json
import os
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from . import transforms as T

DEIM_POLICY = (4 / 160, 78 / 160, 148 / 160)


def read_image(path: str) -> np.ndarray:
    """A grey (or colour, converted to grey) 8/16-bit image -> [H, W] float32 in [0, 1]."""
    im = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if im is None:
        raise FileNotFoundError(f"cannot read image {path}")
    if im.ndim == 3:
        im = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY if im.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    scale = 65535.0 if im.dtype == np.uint16 else 255.0
    return im.astype(np.float32) / scale


class PairedDetection(Dataset):
    def __init__(self, root: str, input_size: Tuple[int, int] = (256, 320), train: bool = True,
                 load_clear: bool = True, augment: Optional[Dict] = None, crop: Optional[Dict] = None,
                 num_epochs: int = 1, max_images: Optional[int] = None) -> None:
        self.root = root
        with open(os.path.join(root, "annotations.json")) as f:
            coco = json.load(f)
        cats = sorted(coco["categories"], key=lambda c: c["id"])
        self.class_names = [c["name"] for c in cats]
        self.cat_to_label = {c["id"]: i for i, c in enumerate(cats)}
        self.images = coco["images"][:max_images] if max_images else coco["images"]
        by_image: Dict[int, List] = {im["id"]: [] for im in self.images}
        for a in coco["annotations"]:
            if a["image_id"] in by_image and not a.get("iscrowd", 0):
                by_image[a["image_id"]].append(a)
        self.anns = [by_image[im["id"]] for im in self.images]
        self.input_size = tuple(input_size)
        self.train = train
        self.load_clear = load_clear
        self.aug = dict(flip_p=0.5, photometric_p=0.5, mosaic_p=0.5, mosaic_size=320, zoomout_p=0.5,
                        zoomout_side=(1.0, 4.0), ioucrop_p=0.8, mixup_p=0.5, policy=DEIM_POLICY)
        self.aug.update(augment or {})
        self.crop = crop  # {"size": [h, w], "p_target": 0.8} or None
        self.num_epochs = num_epochs
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.images)

    # --- policy -------------------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def stage(self) -> str:
        """"plain" (flip+resize), "mosaic" (full policy) or "no_mosaic", from the run fraction."""
        if not self.train:
            return "eval"
        frac = self.epoch / max(self.num_epochs, 1)
        start, mosaic_stop, stop = self.aug["policy"]
        if frac < start or frac >= stop:
            return "plain"
        return "mosaic" if frac < mosaic_stop else "no_mosaic"

    # --- items --------------------------------------------------------------------------------------
    def load(self, index: int) -> T.Sample:
        rec = self.images[index]
        blur = read_image(os.path.join(self.root, rec["file_name"]))
        clear = None
        if self.load_clear:
            clear = read_image(os.path.join(self.root, rec.get("sharp_file", rec["file_name"])))
            if clear.shape != blur.shape:
                raise ValueError(f"{rec['file_name']}: sharp {clear.shape} and blurred {blur.shape} differ")
        anns = self.anns[index]
        boxes = np.array([[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                          for a in anns], np.float32).reshape(-1, 4)
        labels = np.array([self.cat_to_label[a["category_id"]] for a in anns], np.int64)
        return {"blur": blur, "clear": clear, "boxes": boxes, "labels": labels}

    def __getitem__(self, item):
        index, seed = item if isinstance(item, tuple) else (item, item)
        rng = np.random.default_rng(seed)
        stage = self.stage()
        a = self.aug
        if stage == "mosaic" and rng.random() < a["mosaic_p"]:
            others = rng.integers(0, len(self), 3)
            s = T.mosaic([self.load(index)] + [self.load(int(i)) for i in others], rng, size=a["mosaic_size"])
            s = T.photometric(s, rng, a["photometric_p"])
        else:
            s = self.load(index)
            if stage in ("mosaic", "no_mosaic"):
                s = T.photometric(s, rng, a["photometric_p"])
                s = T.zoom_out(s, rng, a["zoomout_p"], tuple(a["zoomout_side"]))
                s = T.iou_crop(s, rng, a["ioucrop_p"])
        s = T.sanitize(s)
        if stage != "eval":
            s = T.hflip(s, rng, a["flip_p"])
        s = T.resize(s, self.input_size)
        if self.crop and stage != "eval":
            s = T.target_crop(s, rng, tuple(self.crop["size"]), self.crop.get("p_target", 0.8))
        s = T.sanitize(s)
        return self.to_tensors(s, index)

    def to_tensors(self, s: T.Sample, index: int):
        h, w = s["blur"].shape
        boxes = torch.from_numpy(s["boxes"]).reshape(-1, 4)
        cxcywh = torch.stack([(boxes[:, 0] + boxes[:, 2]) / 2 / w, (boxes[:, 1] + boxes[:, 3]) / 2 / h,
                              (boxes[:, 2] - boxes[:, 0]) / w, (boxes[:, 3] - boxes[:, 1]) / h], 1)
        rec = self.images[index]
        target = {"labels": torch.from_numpy(s["labels"]).long(), "boxes": cxcywh.float(),
                  "image_id": int(rec["id"]), "orig_size": torch.tensor([rec["width"], rec["height"]])}

        def grey3(im):
            return torch.from_numpy(np.ascontiguousarray(im))[None].expand(3, h, w).contiguous()
        clear = grey3(s["clear"]) if s.get("clear") is not None else None
        return grey3(s["blur"]), clear, target


class PairCollate:
    """Stacks a batch: (blur [B,3,H,W], clear [B,3,H,W] or None, targets list); MixUp while the
    dataset's stage is "mosaic" (the first part of the DEIM policy), with prob `mixup_p`."""

    def __init__(self, dataset: Optional[PairedDetection] = None, mixup_p: float = 0.0):
        self.dataset = dataset
        self.mixup_p = mixup_p

    def __call__(self, batch):
        blur = torch.stack([b[0] for b in batch])
        clear = torch.stack([b[1] for b in batch]) if batch[0][1] is not None else None
        targets = [b[2] for b in batch]
        if self.dataset is not None and self.mixup_p > 0 and self.dataset.stage() == "mosaic":
            rng = np.random.default_rng(targets[0]["image_id"] * 7919 + self.dataset.epoch)
            blur, clear, targets = T.mixup(blur, clear, targets, rng, self.mixup_p)
        return blur, clear, targets


class EpochSampler(Sampler):
    """Deterministic per-epoch order: `samples_per_epoch` (index, seed) items drawn as shuffled passes
    over the dataset from (seed, epoch); `set_epoch(e, start)` skips the first `start` items (resume)
    without loading them. Under DDP each rank takes every world-th item."""

    def __init__(self, n: int, samples_per_epoch: Optional[int] = None, seed: int = 0, rank: int = 0,
                 world_size: int = 1) -> None:
        self.n = n
        self.samples_per_epoch = samples_per_epoch or n
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def order(self) -> List[Tuple[int, int]]:
        g = np.random.default_rng([self.seed, self.epoch])
        reps = -(-self.samples_per_epoch // self.n)
        idx = np.concatenate([g.permutation(self.n) for _ in range(reps)])[:self.samples_per_epoch]
        seeds = g.integers(0, 2 ** 62, len(idx))
        items = list(zip(idx.tolist(), seeds.tolist()))
        return items[self.rank::self.world_size]

    def __iter__(self):
        return iter(self.order()[self.start:])

    def __len__(self) -> int:
        return max(len(self.order()) - self.start, 0)


def build_dataset(cfg: Dict, split: str, root_dir: str, num_epochs: int = 1, load_clear: bool = True
                  ) -> PairedDetection:
    """cfg = the config's "data" mapping; split "train" or "val"."""
    path = cfg[split]
    if not os.path.isabs(path):
        path = os.path.join(root_dir, path)
    return PairedDetection(path, tuple(cfg.get("input_size", (256, 320))), train=(split == "train"),
                           load_clear=load_clear, augment=cfg.get("augment"),
                           crop=cfg.get("crop") if split == "train" else None, num_epochs=num_epochs,
                           max_images=cfg.get(f"max_{split}_images"))
