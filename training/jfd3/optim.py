"""Optimisation (jfd3_spec.md §4.6): AdamW parameter groups, quadratic warm-up + flat LR, EMA.

Groups (regexes on parameter names, as DEIM-N's config; disjoint):
    backbone, name without "norm"          lr 4e-4              (all bn, lab and FSGM params)
    backbone, name with "norm"             lr 4e-4, wd 0
    encoder/decoder with norm|bn|bias      lr 8e-4, wd 0
    everything else (incl. deblur.*)       lr 8e-4, wd 1e-4
LR(it) = base·(it/warmup)² for it < warmup, then flat (optionally a cosine tail, off by default).
"""
from __future__ import annotations

import copy
import math
import re
from typing import Dict, List, Optional

import torch
from torch import nn

GROUP_PATTERNS = [
    # (regex, overrides); the regexes are DEIM's, with its precedence quirks: `(?!.*norm|bn)` only
    # excludes names containing "norm" (or starting with "bn"), so backbone bn params fall in group 0.
    (r"^(?=.*backbone)(?!.*norm|bn).*$", {"lr": "backbone_lr"}),
    (r"^(?=.*backbone)(?=.*norm|bn).*$", {"lr": "backbone_lr", "weight_decay": 0.0}),
    (r"^(?=.*(?:encoder|decoder))(?=.*(?:norm|bn|bias)).*$", {"weight_decay": 0.0}),
]


def param_groups(model: nn.Module, lr: float, backbone_lr: float, weight_decay: float) -> List[Dict]:
    """AdamW groups of §4.6; every trainable parameter lands in exactly one group (the last: default)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    taken = set()
    groups = []
    for pattern, over in GROUP_PATTERNS:
        rx = re.compile(pattern)
        names = [n for n, _ in named if rx.match(n) and n not in taken]
        taken.update(names)
        g = {"params": [p for n, p in named if n in names], "names": names, "lr": lr, "weight_decay": weight_decay}
        for k, v in over.items():
            g[k] = backbone_lr if v == "backbone_lr" else v
        groups.append(g)
    rest = [n for n, _ in named if n not in taken]
    groups.append({"params": [p for n, p in named if n in rest], "names": rest, "lr": lr,
                   "weight_decay": weight_decay})
    for g in groups:
        g["initial_lr"] = g["lr"]
    return [g for g in groups if g["params"]]


def build_optimizer(model: nn.Module, cfg: Dict) -> torch.optim.AdamW:
    groups = param_groups(model, cfg.get("lr", 8e-4), cfg.get("backbone_lr", 4e-4), cfg.get("weight_decay", 1e-4))
    opt = torch.optim.AdamW([{k: v for k, v in g.items() if k != "names"} for g in groups],
                            lr=cfg.get("lr", 8e-4), betas=tuple(cfg.get("betas", (0.9, 0.999))),
                            weight_decay=cfg.get("weight_decay", 1e-4))
    opt.group_names = [g["names"] for g in groups]  # for tests and logs
    return opt


class WarmupFlatLR:
    """LR factor: (it/warmup)² during warm-up, 1 afterwards; with `cosine_from` (a step) a cosine decay
    to `min_factor` at `total_steps`. Call `step(it)` before each optimiser step."""

    def __init__(self, optimizer: torch.optim.Optimizer, warmup_steps: int = 2000,
                 total_steps: Optional[int] = None, cosine_from: Optional[int] = None, min_factor: float = 0.05):
        self.optimizer = optimizer
        self.warmup_steps = warmup_steps
        self.total_steps = total_steps
        self.cosine_from = cosine_from
        self.min_factor = min_factor
        self.last_step = 0

    def factor(self, it: int) -> float:
        if self.warmup_steps > 0 and it < self.warmup_steps:
            return (it / self.warmup_steps) ** 2
        if self.cosine_from is not None and self.total_steps and it >= self.cosine_from:
            span = max(self.total_steps - self.cosine_from, 1)
            t = min((it - self.cosine_from) / span, 1.0)
            return self.min_factor + (1 - self.min_factor) * 0.5 * (1 + math.cos(math.pi * t))
        return 1.0

    def step(self, it: int) -> float:
        self.last_step = it
        f = self.factor(it)
        for g in self.optimizer.param_groups:
            g["lr"] = g["initial_lr"] * f
        return f

    def state_dict(self) -> Dict:
        return {"last_step": self.last_step}

    def load_state_dict(self, state: Dict) -> None:
        self.last_step = state["last_step"]


def build_scheduler(optimizer, cfg: Dict, total_steps: int) -> WarmupFlatLR:
    cos = cfg.get("cosine_from")
    if isinstance(cos, float) and cos <= 1.0:
        cos = int(cos * total_steps)  # a fraction of the run
    return WarmupFlatLR(optimizer, cfg.get("warmup_steps", 2000), total_steps, cos, cfg.get("min_lr_factor", 0.05))


def clip_gradients(model: nn.Module, max_norm: float) -> float:
    """Max-norm clipping (0.1 in DEIM); returns the total norm before clipping."""
    params = [p for p in model.parameters() if p.grad is not None]
    if not params or max_norm <= 0:
        return 0.0
    return float(torch.nn.utils.clip_grad_norm_(params, max_norm))


class ModelEMA:
    """EMA of the model's float state: decay(u) = decay·(1 − e^(−u/warmups)), u = number of updates.

    Averaged: trainable parameters and float buffers (BN running statistics). Copied: integer tensors
    (num_batches_tracked) and frozen parameters (requires_grad=False: `up`, `reg_scale`), which do
    not train.
    """

    def __init__(self, model: nn.Module, decay: float = 0.9999, warmups: int = 1000):
        self.module = copy.deepcopy(_unwrap(model)).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.warmups = warmups
        self.updates = 0
        src = _unwrap(model)
        frozen = {n for n, p in src.named_parameters() if not p.requires_grad}
        self._averaged = {k for k, v in src.state_dict().items() if v.dtype.is_floating_point and k not in frozen}

    def decay_at(self, updates: int) -> float:
        return self.decay * (1 - math.exp(-updates / self.warmups))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay_at(self.updates)
        msd = _unwrap(model).state_dict()
        for k, v in self.module.state_dict().items():
            if k in self._averaged:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])

    def state_dict(self) -> Dict:
        return {"module": self.module.state_dict(), "updates": self.updates, "decay": self.decay,
                "warmups": self.warmups}

    def load_state_dict(self, state: Dict) -> None:
        self.module.load_state_dict(state["module"])
        self.updates = state["updates"]


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") and isinstance(model.module, nn.Module) else model


def build_ema(model: nn.Module, cfg: Dict) -> ModelEMA:
    return ModelEMA(model, cfg.get("decay", 0.9999), cfg.get("warmups", 1000))
