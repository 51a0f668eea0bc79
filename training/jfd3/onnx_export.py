"""Export the JFD3 inference graph to ONNX, so peer runtimes (ONNX Runtime) run the same model.

    /usr/bin/python3 -m jfd3.onnx_export --model MODEL.safetensors --size 512x640 --out M.onnx

The graph takes `images` [1,3,H,W] (float, [0,1], RGB) and returns `labels` [K] int64,
`boxes` [K,4] (x1,y1,x2,y2 in pixels of an W×H image) and `scores` [K], K = the top queries.
The size is fixed at export: the size-dependent tables (positional embedding, anchors, the
high-pass mask, attention windows) become constants. torch.fft has no ONNX export in torch
1.13, so the high-pass filter switches to its exact band-limited DFT form (jfd3_spec.md §2.3.2
option b: dense matmuls with cos/sin matrices of the passing rows/columns).
"""
from __future__ import annotations

import argparse
import sys
import warnings
from typing import Tuple

import torch
from torch import nn

from .export import ModelFileError, load_model
from .models.jfd3 import JFD3
from .models.postprocess import PostProcessor
from .safetensors_io import SafetensorsError

OPSET = 16  # GridSample needs 16


class InferenceGraph(nn.Module):
    """image -> (labels, boxes, scores) for one image of a fixed size."""

    def __init__(self, model: JFD3, size: Tuple[int, int], num_top_queries: int = 300):
        super().__init__()
        self.model = model
        self.post = PostProcessor(num_classes=model.num_classes, num_top_queries=num_top_queries)
        self.register_buffer("orig_size", torch.tensor([[size[1], size[0]]]), persistent=False)

    def forward(self, images: torch.Tensor):
        result = self.post(self.model(images), self.orig_size)[0]
        return result["labels"], result["boxes"], result["scores"]


def use_dft_highpass(model: nn.Module, enabled: bool = True) -> int:
    """Switch every high-pass filter to (or from) its matmul DFT form; returns how many."""
    n = 0
    for m in model.modules():
        if hasattr(m, "use_dft_matmul"):
            m.use_dft_matmul = enabled
            n += 1
    return n


def export_onnx(model: JFD3, path: str, size: Tuple[int, int], opset: int = OPSET) -> None:
    h, w = size
    if h % 32 or w % 32:
        raise ValueError(f"size {h}x{w}: H and W must be multiples of 32")
    tokens = (h // 16) * (w // 16) + (h // 32) * (w // 32)
    queries = min(model.decoder.num_queries, tokens)
    model = model.eval()
    if model.backbone.use_guide and use_dft_highpass(model) == 0:
        raise RuntimeError("the model has FSGM but no high-pass filter with a DFT path")
    graph = InferenceGraph(model, size, num_top_queries=queries).eval()
    example = torch.rand(1, 3, h, w)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings about constant size tables
        torch.onnx.export(graph, (example,), path, opset_version=opset,
                          input_names=["images"], output_names=["labels", "boxes", "scores"],
                          do_constant_folding=True)
    use_dft_highpass(model, False)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--size", default="512x640", help="HxW, multiples of 32")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    try:
        model, _ = load_model(args.model)
    except (ModelFileError, SafetensorsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    export_onnx(model, args.out, (h, w))
    print(f"wrote {args.out} ({h}x{w}, opset {OPSET})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
