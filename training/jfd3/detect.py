"""Run the PyTorch reference model on image files and print the detections.

    /usr/bin/python3 -m jfd3.detect --model MODEL.safetensors [--threshold 0.4] IMAGE...

This is the reference path (slow, for checking); the C++ engine's jfd3_detect is the tool to
use on real streams.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import torch

from .export import ModelFileError, load_model
from .models.postprocess import PostProcessor
from .preprocess import to_model_input
from .safetensors_io import SafetensorsError


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True, help="a jfd3 .safetensors model")
    parser.add_argument("--threshold", type=float, default=0.4, help="display score threshold")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("images", nargs="+")
    args = parser.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        model, meta = load_model(args.model)
    except (ModelFileError, SafetensorsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    names = json.loads(meta["class_names"])
    post = PostProcessor(num_classes=model.num_classes)
    print(f"model {args.model}: {meta['arch']}, classes {names}, trained on: "
          f"{meta.get('trained_on', '?')}")
    times, failures = [], 0
    for path in args.images:
        frame = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if frame is None:
            print(f"{path}: cannot read the image", file=sys.stderr)
            failures += 1
            continue
        h, w = frame.shape[:2]
        x = to_model_input(frame)
        t0 = time.perf_counter()
        with torch.no_grad():
            result = post(model(x), torch.tensor([[w, h]]))[0]
        ms = 1e3 * (time.perf_counter() - t0)
        times.append(ms)
        keep = result["scores"] >= args.threshold
        print(f"{path}: {w}x{h}, input {x.shape[3]}x{x.shape[2]}, {ms:.0f} ms, "
              f"{int(keep.sum())} detections >= {args.threshold} "
              f"(best score {float(result['scores'].max()):.3f})")
        for s, l, b in zip(result["scores"][keep], result["labels"][keep], result["boxes"][keep]):
            x1, y1, x2, y2 = (float(v) for v in b)
            print(f"  {names[int(l)]:<10} {float(s):.3f}  [{x1:.1f}, {y1:.1f}, {x2:.1f}, {y2:.1f}]")
    if times:
        times.sort()
        print(f"summary: {len(times)} images, median {times[len(times) // 2]:.0f} ms/image, "
              f"{failures} unreadable")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
