#!/usr/bin/env bash
# The main job on the bundled default: the shipped model (models/jfd3_n.safetensors) on a bundled,
# motion-blurred val sequence, with the C++ engine: one line per frame (detections, latency), the
# latency per stage, then the AP summary against the sequence's boxes.
#
# The sequence: the CC0 val clip test/fixtures/IR_DRONE_025.mp4 (an F450 drone; not in the training
# split) and its boxes (test/fixtures/IR_DRONE_025.labels.json, its val.json entry), every 5th frame
# blurred by jfd3_blur with the benchmark's recipe (scripts/make_benchmark.sh: balanced levels, seed 1,
# lengths 1-128 px), so it is a 61-frame slice of the standard blurred benchmark.
#
#   scripts/demo.sh [--model FILE.safetensors] [jfd3_detect options]   the blurred sequence, AP summary
#   scripts/demo.sh [--model FILE] -- INPUT...                           your own images / folder / video
source "$(dirname "$0")/common.sh"
jfd3_install_deps
jfd3_build >/dev/null
BIN="$JFD3_WS/devel/lib/jfd3_ros"
OUT="$JFD3_ROOT/build/demo"
mkdir -p "$OUT"

model="$JFD3_ROOT/models/jfd3_n.safetensors"
if [ "${1:-}" = "--model" ]; then
  model="$2"
  shift 2
fi
[ -f "$model" ] || { log "no model at $model"; exit 1; }

if [ "${1:-}" = "--" ]; then
  shift
  exec "$BIN/jfd3_detect" --model "$model" --threads 2 --out "$OUT/detections.json" "$@"
fi

seq_dir="$OUT/IR_DRONE_025_blurred"
if [ ! -f "$seq_dir/annotations.json" ]; then
  log "blurring the demo sequence into $seq_dir"
  rm -rf "$seq_dir.partial"
  "$BIN/jfd3_blur" --split "$JFD3_ROOT/test/fixtures/IR_DRONE_025.labels.json" \
    --video-root "$JFD3_ROOT/test/fixtures" --step 5 --mono --levels balanced --seed 1 \
    --length-min 1 --length-max 128 --border reflect --noise-sigma 0 --progress 0 \
    --out "$seq_dir.partial" >/dev/null
  mv "$seq_dir.partial" "$seq_dir"
fi

"$BIN/jfd3_detect" --model "$model" --threads 2 --coco "$seq_dir/annotations.json" --image-root "$seq_dir" \
  --out "$OUT/detections.json" "$@"
echo
echo "AP on the blurred demo sequence (61 frames of the val clip IR_DRONE_025, COCO metrics):"
"$BIN/jfd3_eval" "$seq_dir/annotations.json" "$OUT/detections.json" --by blur_level
