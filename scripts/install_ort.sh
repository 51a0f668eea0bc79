#!/usr/bin/env bash
# Installs ONNX Runtime's CPU library for the peer benchmark (jfd3_bench) from the npm registry
# into build/ort (ignored by git). The package ships libonnxruntime.so and its node binding; its
# install script (which would fetch GPU extras) is skipped. Idempotent.
source "$(dirname "$0")/common.sh"
ORT_VERSION="${ORT_VERSION:-1.31.1}"
dir="$JFD3_ROOT/build/ort"
if [ -f "$dir/node_modules/onnxruntime-node/package.json" ]; then
  log "onnxruntime-node already in $dir"
  exit 0
fi
command -v npm >/dev/null || { log "npm is missing: apt-get install nodejs npm"; exit 1; }
mkdir -p "$dir"
(cd "$dir" && npm install --ignore-scripts --no-audit --no-fund --silent "onnxruntime-node@$ORT_VERSION")
log "onnxruntime-node $ORT_VERSION installed in $dir"
