"""Train JFD3-N, its +FDD ablation or the DEIM-N baseline (jfd3_spec.md §4; issue 6).

    /usr/bin/python3 -m jfd3.train --config training/configs/jfd3_n.json --out RUN_DIR [--resume]
        [--set schedule.epochs=3 --set data.crop.size=[192,192] ...] [--threads 2] [--device cpu|cuda]

The run folder gets config.json (the merged config), checkpoint.pt (latest: model, EMA, optimiser,
scheduler, step, RNG; written atomically every `schedule.checkpoint_every` steps and at the end of
each epoch), loss.csv + loss.png, train.log-style progress on stdout, and at the end model.safetensors
(the EMA weights, export.export_safetensors with full metadata) and, when a val set is configured,
val_detections.json (COCO results for jfd3_eval). The same code runs on CPU and CUDA (device auto) and
under torchrun (DDP from the WORLD_SIZE/RANK/LOCAL_RANK environment).
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import os
import random
import subprocess
import sys
import time
from typing import Dict, List

import numpy as np
import torch

from .data import EpochSampler, PairCollate, build_dataset
from .engine import evaluate, train_one_epoch
from .export import export_safetensors
from .losses import build_criterion
from .models.jfd3 import build_model, count_parameters
from .optim import build_ema, build_optimizer, build_scheduler

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DEFAULTS: Dict = {
    "model": {"arch": "jfd3-n", "num_classes": 4, "num_queries": 300, "activation": "silu", "hpf_mode": "hard"},
    "data": {"train": "build/train_data/svanstrom_train", "val": None, "input_size": [256, 320], "crop": None,
             "augment": {}, "num_workers": 0, "samples_per_epoch": None},
    "loss": {"matcher": {"cost_class": 2.0, "cost_bbox": 5.0, "cost_giou": 2.0, "alpha": 0.25, "gamma": 2.0},
             "weight_dict": {"loss_mal": 1.0, "loss_bbox": 5.0, "loss_giou": 2.0, "loss_fgl": 0.15,
                             "loss_ddf": 1.5, "loss_deblur": 0.4, "loss_BR": 0.2},
             "lambda_switch_epoch": 20 / 160, "lambda_deblur_after": 0.01, "lambda_br_after": 0.01,
             "mal_gamma": 1.5, "ddf_temperature": 5.0, "use_uni_set": True, "deb_reduction": "mean"},
    "optim": {"lr": 8e-4, "backbone_lr": 4e-4, "weight_decay": 1e-4, "betas": [0.9, 0.999], "warmup_steps": 2000,
              "cosine_from": None, "min_lr_factor": 0.05, "clip_max_norm": 0.1},
    "ema": {"decay": 0.9999, "warmups": 1000},
    "schedule": {"epochs": 1, "batch_size": 4, "max_steps": None, "checkpoint_every": 200, "log_every": 10},
    "runtime": {"device": "auto", "threads": None, "channels_last": True, "amp": "auto", "seed": 0},
    "trained_on": "",
}


def deep_merge(base: Dict, over: Dict) -> Dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_override(cfg: Dict, item: str) -> None:
    """`a.b.c=VALUE` (VALUE parsed as JSON when it parses, else a string)."""
    key, _, raw = item.partition("=")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    node = cfg
    parts = key.split(".")
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            node[p] = {}
        node = node[p]
    node[parts[-1]] = value


def load_config(path: str, overrides: List[str]) -> Dict:
    with open(path) as f:
        cfg = deep_merge(DEFAULTS, json.load(f))
    for item in overrides:
        apply_override(cfg, item)
    return cfg


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def log(msg: str) -> None:
    print(f"[train {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def fmt_time(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


# ---------------------------------------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------------------------------------
CSV_FIELDS = ["step", "epoch", "lr", "loss", "loss_mal", "loss_bbox", "loss_giou", "loss_fgl", "loss_ddf",
              "loss_deblur", "loss_BR", "grad_norm", "sec_per_img", "cpu_sec_per_img"]


def plot_curves(csv_path: str, png_path: str) -> bool:
    """loss.csv -> loss.png (matplotlib, Debian's python3-matplotlib); False when matplotlib is absent."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return False
    steps = np.array([float(r["step"]) for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    win = max(1, len(rows) // 50)
    for name in CSV_FIELDS[3:11]:
        vals = np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])
        if np.all(np.isnan(vals)):
            continue
        smooth = np.convolve(np.nan_to_num(vals), np.ones(win) / win, mode="valid")
        ax = axes[0] if name == "loss" else axes[1]
        ax.plot(steps[win - 1:], smooth, label=name)
    axes[0].set_title("total loss (weighted)")
    axes[1].set_title("weighted terms, summed over outputs")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path + ".tmp.png", dpi=90)
    plt.close(fig)
    os.replace(png_path + ".tmp.png", png_path)
    return True


# ---------------------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------------------

def save_checkpoint(path: str, model, ema, optimizer, scheduler, state: Dict, cfg: Dict) -> None:
    ckpt = {"model": _unwrap(model).state_dict(), "ema": ema.state_dict() if ema else None,
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "state": dict(state),
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
            "config": cfg}
    tmp = path + ".tmp"
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str, model, ema, optimizer, scheduler) -> Dict:
    ckpt = torch.load(path, map_location="cpu")
    _unwrap(model).load_state_dict(ckpt["model"])
    if ema is not None and ckpt.get("ema"):
        ema.load_state_dict(ckpt["ema"])
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    rng = ckpt["rng"]
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return ckpt["state"]


def init_weights(model, path: str) -> None:
    """Start from a .safetensors (e.g. an earlier run's export) or a .pth/.pt state_dict (DEIM/D-FINE
    style: "ema"."module" or "model" preferred): every tensor whose name and shape match is loaded;
    the rest (e.g. FSGM, or other class counts) keep their initialisation."""
    if path.endswith(".safetensors"):
        from .safetensors_io import load_safetensors
        tensors, _ = load_safetensors(path)
    else:
        obj = torch.load(path, map_location="cpu")
        tensors = (obj.get("ema") or {}).get("module") or obj.get("model") or obj
    own = model.state_dict()
    take = {k: v for k, v in tensors.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    model.load_state_dict(take, strict=False)
    log(f"init_from {path}: {len(take)}/{len(own)} tensors loaded")


def _unwrap(model):
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


# ---------------------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------------------

def run(cfg: Dict, out_dir: str, resume: bool = False) -> Dict:
    """Train per `cfg` into `out_dir`; returns a summary dict (steps, final losses, paths)."""
    rt = cfg["runtime"]
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if rt.get("threads"):
        torch.set_num_threads(int(rt["threads"]))
    if rt["device"] == "auto":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if torch.cuda.is_available() \
            else torch.device("cpu")
    else:
        device = torch.device(rt["device"])
    distributed = world > 1
    if distributed:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    main_proc = rank == 0
    seed = int(rt.get("seed", 0))
    torch.manual_seed(seed + rank)
    np.random.seed(seed + rank)
    random.seed(seed + rank)
    os.makedirs(out_dir, exist_ok=True)

    arch = cfg["model"]["arch"]
    dual = arch != "deim-n"
    sch = cfg["schedule"]
    dcfg = cfg["data"]
    train_set = build_dataset(dcfg, "train", REPO_ROOT, num_epochs=sch["epochs"], load_clear=dual)
    class_names = train_set.class_names
    if cfg["model"]["num_classes"] != len(class_names):
        raise ValueError(f"config has num_classes {cfg['model']['num_classes']}, data has {class_names}")
    bs = int(sch["batch_size"])
    sampler = EpochSampler(len(train_set), dcfg.get("samples_per_epoch"), seed, rank, world)
    steps_per_epoch = len(sampler.order()) // bs
    # The schedule (warm-up, λ switch, cosine tail) follows the planned run; max_steps only stops early
    # (throughput probes, tests), so a run stopped and resumed follows the same curve.
    total_steps = int(sch["epochs"]) * steps_per_epoch
    stop_step = min(total_steps, int(sch["max_steps"])) if sch.get("max_steps") else total_steps
    lcfg = dict(cfg["loss"])
    switch = lcfg.pop("lambda_switch_epoch", None)
    if switch is not None:  # a fraction (< 1) of the run or an epoch number
        lcfg["lambda_switch_step"] = int(switch * total_steps) if switch < 1 else int(switch * steps_per_epoch)
    criterion = build_criterion(lcfg, len(class_names), dual, distributed)

    mcfg = dict(cfg["model"])
    init_from = mcfg.pop("init_from", None)
    model = build_model(mcfg)
    if init_from and not (resume and os.path.exists(os.path.join(out_dir, "checkpoint.pt"))):
        init_weights(model, init_from if os.path.isabs(init_from) else os.path.join(REPO_ROOT, init_from))
    model = model.to(device)
    if rt.get("channels_last", True):
        model = model.to(memory_format=torch.channels_last)
    ema = build_ema(model, cfg["ema"])
    optimizer = build_optimizer(model, cfg["optim"])
    scheduler = build_scheduler(optimizer, cfg["optim"], total_steps)
    if distributed:
        model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    amp_dtype = None
    if rt.get("amp", "auto") in ("auto", "bf16") and device.type == "cuda" and torch.cuda.is_bf16_supported():
        amp_dtype = torch.bfloat16

    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    csv_path = os.path.join(out_dir, "loss.csv")
    state = {"step": 0, "epoch": 0, "epoch_step": 0}
    if resume and os.path.exists(ckpt_path):
        state = load_checkpoint(ckpt_path, model, ema, optimizer, scheduler)
        log(f"resumed from {ckpt_path} at step {state['step']} (epoch {state['epoch']}, "
            f"step {state['epoch_step']} of it)")
    elif main_proc:
        with open(csv_path, "w", newline="") as f:
            csv.writer(f).writerow(CSV_FIELDS)
    if main_proc:
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(dict(cfg, derived={"steps_per_epoch": steps_per_epoch, "total_steps": total_steps,
                                         "stop_step": stop_step,
                                         "lambda_switch_step": lcfg.get("lambda_switch_step"),
                                         "class_names": class_names, "train_images": len(train_set),
                                         "device": str(device), "world_size": world}), f, indent=2)
        log(f"{arch}: {count_parameters(_unwrap(model)) / 1e6:.2f} M params, {len(train_set)} train images "
            f"{class_names}, input {dcfg['input_size']} crop {dcfg.get('crop')}, batch {bs}×{world}, "
            f"{steps_per_epoch} steps/epoch × {sch['epochs']} epochs = {total_steps} steps (stop at {stop_step}) "
            f"on {device}")

    t0, step0 = time.time(), state["step"]
    ema_sec = [None]

    def on_step(st: Dict, rec: Dict) -> None:
        ema_sec[0] = rec["sec_per_img"] if ema_sec[0] is None else 0.9 * ema_sec[0] + 0.1 * rec["sec_per_img"]
        if not main_proc:
            return
        with open(csv_path, "a", newline="") as f:
            csv.writer(f).writerow([st["step"], st["epoch"]] + [
                f"{rec.get(k, ''):.6g}" if isinstance(rec.get(k), float) else rec.get(k, "")
                for k in CSV_FIELDS[2:]])
        if st["step"] % int(sch["log_every"]) == 0 or st["step"] == stop_step:
            rate = (time.time() - t0) / max(st["step"] - step0, 1)
            terms = " ".join(f"{k[5:]} {rec[k]:.3f}" for k in CSV_FIELDS[4:11] if k in rec)
            log(f"ep {st['epoch'] + 1}/{sch['epochs']} step {st['step']}/{total_steps} loss {rec['loss']:.3f} "
                f"({terms}) lr {rec['lr']:.2e} |g| {rec['grad_norm']:.2f} {ema_sec[0]:.2f} s/img "
                f"ETA {fmt_time(rate * (stop_step - st['step']))}")
        if st["step"] % int(sch["checkpoint_every"]) == 0:
            save_checkpoint(ckpt_path, model, ema, optimizer, scheduler, st, cfg)
            plot_curves(csv_path, os.path.join(out_dir, "loss.png"))

    channels_last = bool(rt.get("channels_last", True))
    while state["step"] < stop_step and state["epoch"] < int(sch["epochs"]):
        train_set.set_epoch(state["epoch"])
        sampler.set_epoch(state["epoch"], state["epoch_step"] * bs)
        loader = torch.utils.data.DataLoader(
            train_set, batch_size=bs, sampler=sampler, drop_last=True, num_workers=int(dcfg["num_workers"]),
            collate_fn=PairCollate(train_set, train_set.aug["mixup_p"]), pin_memory=device.type == "cuda",
            generator=torch.Generator().manual_seed(seed))  # its own seed draw: the global RNG stays resumable
        train_one_epoch(model, criterion, loader, optimizer, scheduler, ema, device, state, dual_branch=dual,
                        clip_max_norm=cfg["optim"]["clip_max_norm"], channels_last=channels_last,
                        amp_dtype=amp_dtype, max_steps=stop_step, on_step=on_step)
        if state["step"] < stop_step or state["epoch_step"] >= steps_per_epoch:
            state["epoch"] += 1
            state["epoch_step"] = 0
        if main_proc:
            save_checkpoint(ckpt_path, model, ema, optimizer, scheduler, state, cfg)

    summary = {"steps": state["step"], "out_dir": out_dir}
    if not main_proc:
        return summary
    plot_curves(csv_path, os.path.join(out_dir, "loss.png"))
    final = ema.module if ema is not None else _unwrap(model)
    final = final.to(memory_format=torch.contiguous_format).eval()
    h, w = dcfg["input_size"]
    model_path = os.path.join(out_dir, "model.safetensors")
    export_safetensors(final.cpu(), model_path, class_names=class_names, input_size=(h, w),
                       trained_on=cfg.get("trained_on") or os.path.basename(str(dcfg["train"])),
                       extra={"data": {"train": dcfg["train"], "val": dcfg.get("val"), "crop": dcfg.get("crop"),
                                       "augment": train_set.aug, "train_images": len(train_set)},
                              "schedule": {"steps": state["step"], "epochs": sch["epochs"], "batch_size": bs,
                                           "world_size": world, "optim": cfg["optim"], "ema": cfg["ema"],
                                           "ema_updates": ema.updates if ema else 0,
                                           "lambda_switch_step": lcfg.get("lambda_switch_step")},
                              "commit": git_commit(), "weights": "ema" if ema is not None else "model",
                              # a fine-tune names what it started from (a stage-1 export, a backbone)
                              "init_from": init_from})
    log(f"exported EMA weights to {model_path}")
    summary["model"] = model_path
    if dcfg.get("val"):
        val_set = build_dataset(dcfg, "val", REPO_ROOT, load_clear=False)
        val_loader = torch.utils.data.DataLoader(val_set, batch_size=bs, shuffle=False,
                                                 collate_fn=PairCollate(), num_workers=int(dcfg["num_workers"]))
        cat_ids = sorted(c for c in val_set.cat_to_label)
        dets = evaluate(final.to(device), val_loader, device, max_images=dcfg.get("max_val_images"),
                        category_ids=cat_ids)
        det_path = os.path.join(out_dir, "val_detections.json")
        with open(det_path, "w") as f:
            json.dump(dets, f)
        log(f"{len(dets)} val detections -> {det_path} (score with jfd3_eval, docs/training.md)")
        summary["val_detections"] = det_path
    log(f"done: {state['step']} steps in {fmt_time(time.time() - t0)}; run folder {out_dir}")
    if distributed:
        torch.distributed.destroy_process_group()
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="training/configs/*.json")
    ap.add_argument("--out", required=True, help="run folder (checkpoints, curves, exported model)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt if present")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="override a config value")
    ap.add_argument("--threads", type=int, help="torch threads (runtime.threads)")
    ap.add_argument("--device", help="cpu | cuda | auto (runtime.device)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set)
    if args.threads:
        cfg["runtime"]["threads"] = args.threads
    if args.device:
        cfg["runtime"]["device"] = args.device
    run(cfg, args.out, args.resume)
    return 0


if __name__ == "__main__":
    sys.exit(main())
