"""Golden tensors for the C++ parity tests, from a fixed-seed reference model.

    /usr/bin/python3 -m jfd3.golden --out DIR

writes
    DIR/reference_model.safetensors   the reference weights (random but fixed; see below)
    DIR/golden_128x160.safetensors    input + every module-boundary tensor + detections
    DIR/golden_512x640.safetensors    the same at one native 640×512 frame

The weights are random with random BatchNorm statistics and random values in every place the
training initialisation sets to zero or one (bbox heads, sampling offsets, gates, LAB, RPB), so
that no layer is an identity and a wrong kernel shows. BatchNorm statistics are first calibrated
on the input itself and then perturbed, which keeps every activation at a sane scale through
the 40-odd layers (pure random statistics make it vanish or explode).

The input is a real IR frame (test/fixtures/IR_DRONE_025_f100.png, CC0, svanstrom_ir val)
resized to each size. Tensor names are the trace names of the model modules (jfd3_spec.md §6):
fdd.F0..F5, backbone.*, fsgm.*, enc.*, dec.*, post.*; "input" is the model input [1,3,H,W].
At 128×160 there are only 100 memory tokens, so that file uses 100 queries (metadata
num_queries); 640×512 uses the model's 300.
"""
from __future__ import annotations

import argparse
import os
import time
from typing import Dict

import cv2
import torch
from torch import nn

from .export import export_safetensors
from .models.jfd3 import JFD3
from .models.postprocess import PostProcessor
from .preprocess import to_model_input
from .safetensors_io import save_safetensors

SEED = 20261212
SIZES = ((128, 160), (512, 640))
REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
SAMPLE_FRAME = os.path.join(REPO, "test", "fixtures", "IR_DRONE_025_f100.png")


def _randomise_constant_parameters(model: nn.Module, gen: torch.Generator) -> None:
    """Give every parameter that its initialisation made constant (zeros, ones) random values."""
    for name, p in model.named_parameters():
        if name.endswith(("reg_scale", ".up", "HPF.cutoff")) or p.dtype != torch.float32:
            continue
        if p.numel() > 1 and bool(p.std() > 0):
            continue  # already random
        with torch.no_grad():
            if bool((p == 1).all()):   # scales (LAB, layer-scale gammas)
                p.copy_(1.0 + 0.4 * (torch.rand(p.shape, generator=gen) - 0.5))
            else:                      # zeros and other constants (biases, heads, offsets, RPB)
                scale = 0.1 if p.dim() <= 1 else p.shape[-1] ** -0.5
                p.copy_(scale * torch.randn(p.shape, generator=gen))


def _calibrate_and_perturb_norms(model: JFD3, image: torch.Tensor, gen: torch.Generator) -> None:
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    model.eval()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: after one pass the stats are the batch's
        m.train()
    with torch.no_grad():
        model(image)
    model.eval()
    with torch.no_grad():
        for m in bns:
            m.momentum = 0.1
            c = m.num_features
            m.running_var.mul_(0.5 + torch.rand(c, generator=gen))
            m.running_mean.add_(0.1 * torch.randn(c, generator=gen) * m.running_var.sqrt())
            m.weight.copy_(0.5 + torch.rand(c, generator=gen))
            m.bias.copy_(0.1 * torch.randn(c, generator=gen))
        for m in model.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.copy_(0.8 + 0.4 * torch.rand(m.weight.shape, generator=gen))
                m.bias.copy_(0.05 * torch.randn(m.bias.shape, generator=gen))


def reference_model(num_classes: int = 1, seed: int = SEED) -> JFD3:
    """The fixed-seed JFD3-N whose weights the C++ parity tests load."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = JFD3(num_classes=num_classes)
    _randomise_constant_parameters(model, gen)
    calib = to_model_input(cv2.imread(SAMPLE_FRAME, cv2.IMREAD_UNCHANGED), (256, 320))
    _calibrate_and_perturb_norms(model, calib, gen)
    return model.eval()


def golden_tensors(model: JFD3, size) -> Dict[str, torch.Tensor]:
    """Run the model at `size` and collect the input, every traced tensor and the detections."""
    h, w = size
    frame = cv2.imread(SAMPLE_FRAME, cv2.IMREAD_UNCHANGED)
    image = to_model_input(frame, (h, w))
    tokens = (h // 16) * (w // 16) + (h // 32) * (w // 32)
    queries = min(300, tokens)
    runner = JFD3(num_classes=model.num_classes, num_queries=queries).eval()
    runner.load_state_dict(model.state_dict())
    trace: Dict[str, torch.Tensor] = {"input": image}
    with torch.no_grad():
        out = runner(image, trace=trace)
        post = PostProcessor(num_classes=model.num_classes, num_top_queries=queries)
        post(out, torch.tensor([[w, h]]), trace=trace)
    return {k: v.detach().contiguous() for k, v in trace.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description="Write the reference weights and golden tensors.")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    model = reference_model()
    export_safetensors(model, os.path.join(args.out, "reference_model.safetensors"),
                       trained_on=f"nothing: fixed-seed random reference weights (seed {SEED})")
    for h, w in SIZES:
        tensors = golden_tensors(model, (h, w))
        path = os.path.join(args.out, f"golden_{h}x{w}.safetensors")
        queries = tensors["dec.topk_idx"].shape[1]
        save_safetensors(path, tensors, {"size": f"{h}x{w}", "num_queries": str(queries),
                                         "seed": str(SEED),
                                         "model": "reference_model.safetensors"})
        mb = sum(t.numel() * t.element_size() for t in tensors.values()) / 2**20
        print(f"golden: {path}: {len(tensors)} tensors, {mb:.1f} MiB")
    print(f"golden: done in {time.time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
