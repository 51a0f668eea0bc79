"""One training epoch and one evaluation pass (DETR's engine.py split).

`train_one_epoch` runs the dual-branch forward (or the single blurred branch for deim-n), the
criterion, clipping, AdamW, the LR schedule and EMA, per step; it calls `on_step(state, record)` after
every step (logging, CSV, checkpoints live in train.py). `evaluate` runs a model on a val loader and
returns COCO detection records (for jfd3_eval) and the mean losses-free summary.
"""
from __future__ import annotations

import math
import time
from contextlib import nullcontext
from typing import Callable, Dict, List, Optional

import torch

from .models.postprocess import PostProcessor
from .optim import clip_gradients


def _to_device(blur, clear, targets, device, channels_last: bool):
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    blur = blur.to(device, non_blocking=True).contiguous(memory_format=fmt)
    if clear is not None:
        clear = clear.to(device, non_blocking=True).contiguous(memory_format=fmt)
    targets = [{k: (v.to(device) if torch.is_tensor(v) else v) for k, v in t.items()} for t in targets]
    return blur, clear, targets


def _outputs_fp32(obj):
    """Losses are computed in fp32 (AMP on GPU)."""
    if torch.is_tensor(obj):
        return obj.float() if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: (_outputs_fp32(v) if k != "dn_meta" else v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_outputs_fp32(v) for v in obj]
    return obj


def train_one_epoch(model, criterion, loader, optimizer, scheduler, ema, device, state: Dict,
                    dual_branch: bool = True, clip_max_norm: float = 0.1, channels_last: bool = False,
                    amp_dtype: Optional[torch.dtype] = None, max_steps: Optional[int] = None,
                    on_step: Optional[Callable[[Dict, Dict], None]] = None) -> Dict:
    """state: {"step": global step, "epoch": epoch, "epoch_step": step within the epoch}; updated in place.
    Returns the epoch's mean of each logged value."""
    model.train()
    criterion.train()
    sums: Dict[str, float] = {}
    count = 0
    t_last, cpu_last = time.time(), time.process_time()
    for blur, clear, targets in loader:
        if max_steps is not None and state["step"] >= max_steps:
            break
        blur, clear, targets = _to_device(blur, clear, targets, device, channels_last)
        lr_factor = scheduler.step(state["step"])
        autocast = (torch.autocast(device_type=device.type, dtype=amp_dtype) if amp_dtype is not None
                    else nullcontext())
        with autocast:
            outputs = model((blur, clear), targets) if dual_branch else model(blur, targets)
        losses = criterion(_outputs_fp32(outputs), targets, step=state["step"])
        loss = criterion.total(losses, state["step"])
        if not math.isfinite(float(loss)):
            raise FloatingPointError(f"step {state['step']}: loss is {float(loss)}: "
                                     + ", ".join(f"{k}={float(v):.4g}" for k, v in losses.items()))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_gradients(model, clip_max_norm)
        optimizer.step()
        if ema is not None:
            ema.update(model)
        now, cpu_now = time.time(), time.process_time()
        # cpu_sec_per_img: process CPU time (all threads); on a shared machine wall time lies, and
        # cpu/threads is what the step would take with the cores to itself.
        record = {"loss": float(loss), "grad_norm": grad_norm, "lr": optimizer.param_groups[-1]["lr"],
                  "lr_factor": lr_factor, "sec_per_img": (now - t_last) / blur.shape[0],
                  "cpu_sec_per_img": (cpu_now - cpu_last) / blur.shape[0], "images": blur.shape[0]}
        t_last, cpu_last = now, cpu_now
        # Per base term, summed over all outputs (final, aux, pre, enc, dn), weighted as in the total.
        for k, v in losses.items():
            base = "_".join(k.split("_")[:2])
            record[base] = record.get(base, 0.0) + criterion.weight(k, state["step"]) * float(v)
        state["step"] += 1
        state["epoch_step"] += 1
        for k, v in record.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
        if on_step is not None:
            on_step(state, record)
    return {k: v / max(count, 1) for k, v in sums.items()}


@torch.no_grad()
def evaluate(model, loader, device, channels_last: bool = False, max_images: Optional[int] = None,
             category_ids: Optional[List[int]] = None, score_threshold: float = 0.0) -> List[Dict]:
    """Run the (EMA) model on blurred val frames; return COCO results [{image_id, category_id, bbox
    [x, y, w, h] in original pixels, score}] for jfd3_eval. category_ids maps label -> COCO id."""
    model.eval()
    post = PostProcessor(num_top_queries=100)
    results: List[Dict] = []
    seen = 0
    for blur, _, targets in loader:
        blur, _, targets = _to_device(blur, None, targets, device, channels_last)
        out = model(blur)
        sizes = torch.stack([t["orig_size"] for t in targets]).to(device)
        for t, det in zip(targets, post(out, sizes)):
            for s, l, b in zip(det["scores"].tolist(), det["labels"].tolist(), det["boxes"].tolist()):
                if s < score_threshold:
                    continue
                cat = category_ids[l] if category_ids else l + 1
                results.append({"image_id": t["image_id"], "category_id": cat,
                                "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "score": s})
        seen += blur.shape[0]
        if max_images is not None and seen >= max_images:
            break
    return results
