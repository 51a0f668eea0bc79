#!/usr/bin/env bash
# Rebuilds the standard blurred benchmark (docs/data_and_eval.md, "The standard benchmark") from
# the real footage in ../shared/data, then checks it with the two trivial baselines (the ground
# truth as detections must score AP 1, no detections AP 0).
#
#   scripts/make_benchmark.sh [OUT_DIR]        default OUT_DIR: build/benchmark
#
# Environment: JFD3_DATA_DIR (default: ../shared/data beside the repository), JFD3_WS (the catkin
# workspace, as for every script here). Each set is built in OUT_DIR/<set>.partial and renamed
# into place only when complete.
source "$(dirname "$0")/common.sh"

DATA="${JFD3_DATA_DIR:-$JFD3_ROOT/../shared/data}"
OUT="${1:-$JFD3_ROOT/build/benchmark}"
# The recipe. Changing any of these makes a different benchmark: keep docs/data_and_eval.md in step.
SEED=1
LENGTH_MAX=128
COMMON=(--mono --levels balanced --seed "$SEED" --length-min 1 --length-max "$LENGTH_MAX"
        --border reflect --noise-sigma 0 --copies 1)

for f in "$DATA/svanstrom_ir/val.json" "$DATA/antiuav_zhaoj9014/annotations.json"; do
  [ -f "$f" ] || { log "missing $f (set JFD3_DATA_DIR to the shared data folder)"; exit 1; }
done

log "building jfd3_blur and jfd3_eval"
jfd3_build jfd3_blur jfd3_eval >/dev/null
BIN="$JFD3_WS/devel/lib/jfd3_ros"
mkdir -p "$OUT"

# make_set NAME jfd3_blur-source-arguments...
make_set() {
  local name="$1"
  shift
  local partial="$OUT/$name.partial"
  rm -rf "$partial"
  log "$name: jfd3_blur $* ${COMMON[*]}"
  "$BIN/jfd3_blur" "$@" "${COMMON[@]}" --progress 250 --out "$partial"
  rm -rf "${OUT:?}/$name"
  mv "$partial" "$OUT/$name"  # every path jfd3_blur records is relative to its --out folder
}

make_set svanstrom_val --split "$DATA/svanstrom_ir/val.json" --step 10
make_set antiuav --coco "$DATA/antiuav_zhaoj9014/annotations.json"

log "checking with the trivial baselines"
for name in svanstrom_val antiuav; do
  gt="$OUT/$name/annotations.json"
  "$BIN/jfd3_eval" --gt-as-dt "$OUT/$name/baseline_gt_dt.json" "$gt" >/dev/null
  echo '[]' > "$OUT/$name/baseline_empty_dt.json"
  for baseline in gt empty; do
    "$BIN/jfd3_eval" "$gt" "$OUT/$name/baseline_${baseline}_dt.json" --by blur_level \
      --json "$OUT/$name/baseline_${baseline}_eval.json" > "$OUT/$name/baseline_${baseline}_eval.txt"
  done
  "$JFD3_PYTHON" - "$OUT/$name" <<'EOF'
import json, sys
d = sys.argv[1]
gt = json.load(open(d + "/baseline_gt_eval.json"))["all"]
empty = json.load(open(d + "/baseline_empty_eval.json"))["all"]
s = json.load(open(d + "/summary.json"))
ok = abs(gt["AP"] - 1) < 1e-9 and abs(gt["AR100"] - 1) < 1e-9 and empty["AP"] == 0 and empty["AR100"] == 0
lv = s["levels"]
print("%-14s %5d images  severe %4d  moderate %4d  mild %4d  (other %d; targets missed %d)"
      "   GT-as-DT AP %.3f AR %.3f | empty AP %.3f AR %.3f  %s"
      % (d.rsplit("/", 1)[-1], s["images"], lv["severe"], lv["moderate"], lv["mild"],
         lv["extreme"] + lv["negligible"], s.get("targets_missed_total", 0),
         gt["AP"], gt["AR100"], empty["AP"], empty["AR100"], "ok" if ok else "UNEXPECTED"))
sys.exit(0 if ok else 1)
EOF
done
log "benchmark in $OUT"
