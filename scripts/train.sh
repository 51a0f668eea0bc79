#!/usr/bin/env bash
# Runs one training config, resumable and background-friendly (docs/training.md).
#
#   scripts/train.sh CONFIG.json [RUN_DIR] [-- extra jfd3.train arguments, e.g. --set schedule.epochs=3]
#
# RUN_DIR defaults to build/runs/<config name>. Re-running the same command resumes from
# RUN_DIR/checkpoint.pt. Output goes to RUN_DIR/train.log as well as the terminal; to leave it running:
#   nohup scripts/train.sh training/configs/jfd3_n.json >/dev/null 2>&1 &
# Environment: JFD3_THREADS (torch threads, default: all cores), JFD3_NICE (default 10: the run yields
# the CPU to interactive work and benchmarks).
source "$(dirname "$0")/common.sh"

[ $# -ge 1 ] || { log "usage: scripts/train.sh CONFIG.json [RUN_DIR] [-- jfd3.train args]"; exit 2; }
CONFIG="$(cd "$(dirname "$1")" && pwd)/$(basename "$1")"
shift
RUN_DIR="$JFD3_ROOT/build/runs/$(basename "$CONFIG" .json)"
if [ $# -ge 1 ] && [ "$1" != "--" ]; then RUN_DIR="$1"; shift; fi
[ "${1:-}" = "--" ] && shift
mkdir -p "$RUN_DIR"

THREADS="${JFD3_THREADS:-$(nproc)}"
# OpenBLAS (the libblas.so.3 behind torch's Linear) keeps its own pthread pool: match torch's count so
# runs side by side do not oversubscribe the cores.
export OPENBLAS_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS"
log "training $CONFIG -> $RUN_DIR ($THREADS threads; resumes if a checkpoint exists)"
cd "$JFD3_ROOT/training"
nice -n "${JFD3_NICE:-10}" "$JFD3_PYTHON" -u -m jfd3.train --config "$CONFIG" --out "$RUN_DIR" --resume \
  --threads "$THREADS" "$@" 2>&1 | tee -a "$RUN_DIR/train.log"
exit "${PIPESTATUS[0]}"
