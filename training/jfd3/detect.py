"""Run the PyTorch reference model on images, a video, or a COCO set.

    /usr/bin/python3 -m jfd3.detect --model MODEL.safetensors [--threshold 0.4] IMAGE...
    /usr/bin/python3 -m jfd3.detect --model MODEL --coco GT.json --image-root DIR --out DT.json
    /usr/bin/python3 -m jfd3.detect --model MODEL --video FILE --video-step N --reference-out REF.json

This is the reference path (slow, for checking); the C++ engine's jfd3_detect is the tool to
use on real streams. `--coco` writes COCO results as jfd3_detect --coco does (top 100 per image), so
jfd3_eval scores both the same way. `--reference-out` writes the detections of every N-th video frame
with the model file's fingerprint: the expected output that test/engine/test_shipped_model.cpp holds the
C++ engine to.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Iterator, List, Tuple

import cv2
import numpy as np
import torch

from .export import ModelFileError, load_model
from .models.postprocess import PostProcessor
from .preprocess import to_model_input
from .safetensors_io import SafetensorsError

MAX_DETECTIONS = 100  # per image, as COCO AP uses and jfd3_detect writes


def file_fingerprint(path: str) -> str:
    """FNV-1a 64 of the file's bytes, as 16 hex digits: the C++ test computes the same to tell that the
    reference was made from the model it is testing (a few seconds for a 15 MB file in Python)."""
    h = 0xCBF29CE484222325
    with open(path, "rb") as f:
        for byte in f.read():
            h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def run_frame(model, post, frame: np.ndarray) -> Tuple[dict, float]:
    """One frame -> ({scores, labels, boxes xyxy px}, milliseconds)."""
    h, w = frame.shape[:2]
    x = to_model_input(frame)
    t0 = time.perf_counter()
    with torch.no_grad():
        result = post(model(x), torch.tensor([[w, h]]))[0]
    return result, 1e3 * (time.perf_counter() - t0)


def video_frames(path: str, step: int) -> Iterator[Tuple[int, np.ndarray]]:
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise OSError(f"{path}: cannot open the video")
    index = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if index % step == 0:
            # As jfd3_detect: IR videos decode to BGR with (nearly) equal channels; run them as grey.
            yield index, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        index += 1


def detections_list(result: dict, width: int, height: int, threshold: float = 0.0) -> List[dict]:
    """Boxes clipped to the frame, as the C++ Detector reports them (the model's own boxes may reach
    past the border). Rounded to 1e-6 in score and 1e-4 px: far below what the engine comparison
    tolerates, and it keeps the committed reference small."""
    out = []
    for s, l, b in zip(result["scores"], result["labels"], result["boxes"]):
        if float(s) < threshold:
            continue
        x1, y1, x2, y2 = (float(v) for v in b)
        box = [min(max(x1, 0.0), width), min(max(y1, 0.0), height), min(max(x2, 0.0), width),
               min(max(y2, 0.0), height)]
        out.append({"label": int(l), "score": round(float(s), 6), "box": [round(v, 4) for v in box]})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", required=True, help="a jfd3 .safetensors model")
    parser.add_argument("--threshold", type=float, default=0.4, help="display score threshold")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--coco", help="COCO ground truth: detect on its images")
    parser.add_argument("--image-root", help="folder the --coco file names are relative to")
    parser.add_argument("--out", help="COCO results JSON (with --coco)")
    parser.add_argument("--video", help="a video file: detect on every --video-step-th frame")
    parser.add_argument("--video-step", type=int, default=1)
    parser.add_argument("--reference-out", help="with --video: write the detections (score >= 0.01) and "
                        "the model fingerprint as the engine's expected output")
    parser.add_argument("images", nargs="*")
    args = parser.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        model, meta = load_model(args.model)
    except (ModelFileError, SafetensorsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    names = json.loads(meta["class_names"])
    post = PostProcessor(num_classes=model.num_classes, num_top_queries=MAX_DETECTIONS)
    print(f"model {args.model}: {meta['arch']}, classes {names}, trained on: "
          f"{meta.get('trained_on', '?')}")

    if args.coco:
        if not args.out:
            parser.error("--coco needs --out")
        gt = json.load(open(args.coco))
        root = args.image_root or "."
        # The model's classes -> the ground truth's category ids, matched by name as jfd3_detect does;
        # detections of a class the ground truth lacks are dropped (after the top 100, as there).
        by_name = {c["name"]: c["id"] for c in gt["categories"]}
        cats = {i: by_name[n] for i, n in enumerate(names) if n in by_name}
        if not cats:
            print(f"{args.coco}: none of the model's classes is a category of the ground truth", file=sys.stderr)
            return 1
        results, times = [], []
        for im in gt["images"]:
            frame = cv2.imread(f"{root}/{im['file_name']}", cv2.IMREAD_UNCHANGED)
            if frame is None:
                print(f"{im['file_name']}: cannot read the image", file=sys.stderr)
                return 1
            result, ms = run_frame(model, post, frame)
            times.append(ms)
            for d in detections_list(result, frame.shape[1], frame.shape[0]):
                if d["label"] not in cats:
                    continue
                x1, y1, x2, y2 = d["box"]
                results.append({"image_id": im["id"], "category_id": cats[d["label"]],
                                "bbox": [x1, y1, x2 - x1, y2 - y1], "score": d["score"]})
        json.dump(results, open(args.out, "w"))
        print(f"summary: {len(times)} images, {len(results)} detections -> {args.out}, "
              f"median {sorted(times)[len(times) // 2]:.0f} ms/image")
        return 0

    if args.video:
        frames = []
        try:
            for index, frame in video_frames(args.video, max(1, args.video_step)):
                result, ms = run_frame(model, post, frame)
                frames.append({"frame": index, "width": int(frame.shape[1]), "height": int(frame.shape[0]),
                               "detections": detections_list(result, frame.shape[1], frame.shape[0], 0.01)})
                best = max((d["score"] for d in frames[-1]["detections"]), default=0.0)
                print(f"frame {index}: {ms:.0f} ms, best score {best:.3f}")
        except OSError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        if not frames:
            print(f"error: {args.video}: no frames decoded", file=sys.stderr)
            return 1
        if args.reference_out:
            ref = {"model_fnv1a64": file_fingerprint(args.model), "video": args.video.split("/")[-1],
                   "video_step": args.video_step, "min_score": 0.01, "frames": frames}
            with open(args.reference_out, "w") as f:
                json.dump(ref, f, separators=(",", ":"))
            print(f"wrote {len(frames)} frames to {args.reference_out}")
        return 0

    times, failures = [], 0
    for path in args.images:
        frame = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if frame is None:
            print(f"{path}: cannot read the image", file=sys.stderr)
            failures += 1
            continue
        h, w = frame.shape[:2]
        result, ms = run_frame(model, post, frame)
        times.append(ms)
        keep = result["scores"] >= args.threshold
        print(f"{path}: {w}x{h}, {ms:.0f} ms, {int(keep.sum())} detections >= {args.threshold} "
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
