#!/usr/bin/env bash
# The main job on the bundled default: detect UAVs in the bundled CC0 IR clip
# (test/fixtures/IR_DRONE_025.mp4) with the C++ engine, printing a line per frame and a summary.
#
# Until the trained model ships (models/jfd3_n.safetensors), this uses the fixed-seed reference
# weights of the parity tests: the whole pipeline runs for real, but those weights are random, so
# the boxes it prints mean nothing yet.
#   scripts/demo.sh [--model FILE.safetensors] [jfd3_detect options] [INPUT...]
source "$(dirname "$0")/common.sh"
jfd3_install_deps
jfd3_build >/dev/null

model="$JFD3_ROOT/models/jfd3_n.safetensors"
if [ "${1:-}" = "--model" ]; then
  model="$2"
  shift 2
elif [ ! -f "$model" ]; then
  model="$JFD3_ROOT/build/reference/reference_model.safetensors"
  if [ ! -f "$model" ]; then
    log "writing the fixed-seed reference weights to build/reference/"
    "$JFD3_PYTHON" -m jfd3.golden --out "$JFD3_ROOT/build/reference" >/dev/null
  fi
  log "no trained model in models/ yet: using the random reference weights (boxes are meaningless)"
fi
args=("$@")
[ ${#args[@]} -gt 0 ] || args=(--video-step 5 "$JFD3_ROOT/test/fixtures/IR_DRONE_025.mp4")
mkdir -p "$JFD3_ROOT/build/demo"
exec "$JFD3_WS/devel/lib/jfd3_ros/jfd3_detect" --model "$model" --threads 2 \
  --out "$JFD3_ROOT/build/demo/detections.json" "${args[@]}"
