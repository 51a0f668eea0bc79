#!/usr/bin/env bash
# Scores a model with the C++ engine on the standard blurred benchmark (scripts/make_benchmark.sh):
# the svanstrom val set blurred (by blur level), the same frames sharp, and the 85 blurred Anti-UAV
# frames (the cross-camera check). What the model card and docs/training.md quote.
#
#   scripts/evaluate.sh MODEL.safetensors [OUT_DIR]       default OUT_DIR: build/eval/<model name>
#
# Writes OUT_DIR/<set>_dt.json (COCO results), <set>_eval.{txt,json} (jfd3_eval) and summary.txt.
# Environment: JFD3_BENCHMARK (default build/benchmark), JFD3_THREADS (default: all cores),
# JFD3_PRECISION (fp32 or bf16, jfd3_detect --precision; default fp32), JFD3_DETECT_ARGS (more
# jfd3_detect options for every set, e.g. "--nms 0.5" or "--size 512x640"; default none: the
# paper's protocol at each frame's own size).
source "$(dirname "$0")/common.sh"

[ $# -ge 1 ] || { log "usage: scripts/evaluate.sh MODEL.safetensors [OUT_DIR]"; exit 2; }
MODEL="$1"
OUT="${2:-$JFD3_ROOT/build/eval/$(basename "$MODEL" .safetensors)}"
BENCH="${JFD3_BENCHMARK:-$JFD3_ROOT/build/benchmark}"
BIN="$JFD3_WS/devel/lib/jfd3_ros"
[ -f "$BENCH/svanstrom_val/annotations.json" ] || { log "no benchmark in $BENCH: run scripts/make_benchmark.sh"; exit 1; }
[ -x "$BIN/jfd3_detect" ] && [ -x "$BIN/jfd3_eval" ] || jfd3_build jfd3_detect jfd3_eval >/dev/null
mkdir -p "$OUT"

# The sharp counterpart of a blurred set: the same images and boxes, file_name -> sharp_file.
"$JFD3_PYTHON" - "$BENCH/svanstrom_val/annotations.json" "$OUT/svanstrom_sharp_gt.json" <<'PY'
import json, sys
gt = json.load(open(sys.argv[1]))
for im in gt["images"]:
    im["file_name"] = im["sharp_file"]
json.dump(gt, open(sys.argv[2], "w"))
PY

run_set() {  # name gt.json image_root [--by attr]
  local name="$1" gt="$2" root="$3"
  shift 3
  log "$name: jfd3_detect over $(basename "$root")"
  "$BIN/jfd3_detect" --model "$MODEL" --threads "${JFD3_THREADS:-$(nproc)}" \
    --precision "${JFD3_PRECISION:-fp32}" ${JFD3_DETECT_ARGS:-} --quiet --coco "$gt" \
    --image-root "$root" --out "$OUT/${name}_dt.json" > "$OUT/${name}_detect.txt"
  "$BIN/jfd3_eval" "$gt" "$OUT/${name}_dt.json" --json "$OUT/${name}_eval.json" "$@" > "$OUT/${name}_eval.txt"
  { echo "== $name"; cat "$OUT/${name}_eval.txt"; echo; } >> "$OUT/summary.txt"
}

: > "$OUT/summary.txt"
echo "model $MODEL (${JFD3_PRECISION:-fp32}${JFD3_DETECT_ARGS:+, $JFD3_DETECT_ARGS})" >> "$OUT/summary.txt"
run_set svanstrom_blurred "$BENCH/svanstrom_val/annotations.json" "$BENCH/svanstrom_val" --by blur_level
run_set svanstrom_sharp "$OUT/svanstrom_sharp_gt.json" "$BENCH/svanstrom_val"
run_set antiuav_blurred "$BENCH/antiuav/annotations.json" "$BENCH/antiuav"
cat "$OUT/summary.txt"
