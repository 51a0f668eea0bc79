"""PyTorch CPU timing of a jfd3 model, and its parameter and MAC counts, for jfd3_bench.

    /usr/bin/python3 -m jfd3.bench_torch --model M.safetensors --size 512x640 --threads 2 \
        --runs 20 --warmup 3 [--input IN.f32] [--onnx OUT.onnx]

Prints one JSON line: median_ms, min_ms, params (inference-path parameters), gmacs, and the top
scores (a cross-check that all runtimes ran the same model). MACs follow the spec's counting
convention (jfd3_spec.md §0): convolutions, transposed convolutions and linear layers, counted
with forward hooks on one run, plus the attention products of nn.MultiheadAttention.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from torch import nn

from .export import load_model
from .models.jfd3 import count_parameters
from .models.postprocess import PostProcessor


def count_macs(model: nn.Module, x: torch.Tensor) -> int:
    total = [0]

    def conv_hook(m, inp, out):
        k = m.weight.shape[2] * m.weight.shape[3]
        if isinstance(m, nn.ConvTranspose2d):
            total[0] += inp[0].numel() * m.out_channels // m.groups * k
        else:
            total[0] += out.numel() * (m.in_channels // m.groups) * k

    def linear_hook(m, inp, out):
        total[0] += out.numel() * m.in_features

    def mha_hook(m, inp, out):
        q, k = inp[0], inp[1]
        total[0] += 2 * q.shape[0] * q.shape[1] * k.shape[1] * m.embed_dim  # q·kᵀ and A·v
        total[0] += (2 * q.shape[1] + 2 * k.shape[1]) * q.shape[0] * m.embed_dim ** 2  # projections

    hooks = []
    for mod in model.modules():
        if isinstance(mod, (nn.Conv2d, nn.ConvTranspose2d)):
            hooks.append(mod.register_forward_hook(conv_hook))
        elif isinstance(mod, nn.Linear) and not isinstance(mod, nn.modules.linear.NonDynamicallyQuantizableLinear):
            hooks.append(mod.register_forward_hook(linear_hook))
        elif isinstance(mod, nn.MultiheadAttention):
            hooks.append(mod.register_forward_hook(mha_hook))
    with torch.no_grad():
        model(x)
    for h in hooks:
        h.remove()
    return total[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--size", default="512x640")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--input", default=None, help="raw float32 [1,3,H,W]")
    parser.add_argument("--onnx", default=None, help="also export the ONNX graph here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.lower().split("x"))
    tokens = (h // 16) * (w // 16) + (h // 32) * (w // 32)
    model, _ = load_model(args.model, num_queries=min(300, tokens))
    params = count_parameters(model, inference_only=True)  # training form, as the paper counts
    model.convert_to_deploy()  # the fair comparison: BN folded, branches merged, as the engine runs
    if args.input:
        x = torch.from_numpy(np.fromfile(args.input, dtype="<f4").reshape(1, 3, h, w).copy())
    else:
        x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    post = PostProcessor(num_classes=model.num_classes, num_top_queries=min(300, tokens))
    sizes = torch.tensor([[w, h]])
    times = []
    with torch.no_grad():
        for i in range(args.warmup + args.runs):
            t0 = time.perf_counter()
            result = post(model(x), sizes)[0]
            if i >= args.warmup:
                times.append(1e3 * (time.perf_counter() - t0))
    macs = count_macs(model, x)
    if args.onnx:
        from .onnx_export import export_onnx
        export_onnx(model, args.onnx, (h, w))
    print(json.dumps({
        "median_ms": statistics.median(times), "min_ms": min(times), "runs": len(times),
        "threads": args.threads, "params": params,
        "gmacs": macs / 1e9, "scores": result["scores"][:5].tolist(),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
