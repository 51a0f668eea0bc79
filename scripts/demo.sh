#!/usr/bin/env bash
# The main job on the bundled default: detect UAVs in the bundled IR frame(s).
#
# Until the trained model ships (models/), this runs the PyTorch reference detector with the
# fixed-seed reference weights: the whole pipeline runs for real, but those weights are random,
# so the boxes it prints mean nothing yet. Pass your own images and --model to use a real model.
#   scripts/demo.sh [--model FILE.safetensors] [IMAGE...]
source "$(dirname "$0")/common.sh"
jfd3_install_deps

model=""
if [ "${1:-}" = "--model" ]; then
  model="$2"
  shift 2
fi
images=("$@")
[ ${#images[@]} -gt 0 ] || images=("$JFD3_ROOT/test/fixtures/IR_DRONE_025_f100.png")

if [ -z "$model" ]; then
  model="$JFD3_ROOT/build/reference/reference_model.safetensors"
  if [ ! -f "$model" ]; then
    log "writing the fixed-seed reference weights to build/reference/"
    "$JFD3_PYTHON" -m jfd3.golden --out "$JFD3_ROOT/build/reference"
  fi
  log "no trained model yet: using the random reference weights (detections are meaningless)"
fi
exec "$JFD3_PYTHON" -m jfd3.detect --model "$model" "${images[@]}"
