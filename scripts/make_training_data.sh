#!/usr/bin/env bash
# Builds the paired training set (docs/training.md, "Data") from the real IR footage: the svanstrom_ir
# train split (221 videos, split by video from the val split that the benchmark uses), every 10th
# decoded frame (consecutive frames at 30 fps are nearly identical), 3 blurred copies per sharp frame
# with --levels balanced, so each sharp frame gets one severe, one moderate and one mild copy.
#
#   scripts/make_training_data.sh [OUT_DIR]       default OUT_DIR: build/train_data/svanstrom_train
#
# About 6,900 sharp frames -> 20,700 pairs (~1.5 GB of PNG). Environment: JFD3_DATA_DIR (default
# ../shared/data beside the repository), JFD3_WS; TRAIN_STEP and TRAIN_COPIES override the recipe
# (keep docs/training.md in step). Built in OUT_DIR.partial and renamed into place when complete.
source "$(dirname "$0")/common.sh"

DATA="${JFD3_DATA_DIR:-$JFD3_ROOT/../shared/data}"
OUT="${1:-$JFD3_ROOT/build/train_data/svanstrom_train}"
STEP="${TRAIN_STEP:-10}"
COPIES="${TRAIN_COPIES:-3}"
# The recipe: the benchmark's blur law (scripts/make_benchmark.sh) with another seed and K copies.
SEED=2
LENGTH_MAX=128

SPLIT="$DATA/svanstrom_ir/train.json"
[ -f "$SPLIT" ] || { log "missing $SPLIT (set JFD3_DATA_DIR to the shared data folder)"; exit 1; }

log "building jfd3_blur"
jfd3_build jfd3_blur >/dev/null
BIN="$JFD3_WS/devel/lib/jfd3_ros"
mkdir -p "$(dirname "$OUT")"
partial="$OUT.partial"
rm -rf "$partial"
log "jfd3_blur --split $SPLIT --step $STEP --copies $COPIES -> $OUT"
"$BIN/jfd3_blur" --split "$SPLIT" --step "$STEP" --mono --levels balanced --seed "$SEED" \
  --length-min 1 --length-max "$LENGTH_MAX" --border reflect --noise-sigma 0 --copies "$COPIES" \
  --progress 500 --out "$partial"
rm -rf "$OUT"
mv "$partial" "$OUT"
"$JFD3_PYTHON" - "$OUT" <<'PY'
import json, sys
s = json.load(open(sys.argv[1] + "/summary.json"))
print("training set %s: %d images, levels %s" % (sys.argv[1], s["images"], s["levels"]))
PY
