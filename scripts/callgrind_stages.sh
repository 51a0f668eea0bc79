#!/usr/bin/env bash
# Deterministic per-stage instruction counts of one Detector frame (valgrind's callgrind), so
# that a regression shows as a number that does not depend on the machine's load.
#
#   scripts/callgrind_stages.sh [--size HxW] [--model FILE] [--json OUT] [--baseline JSON]
#                               [--bench BIN]
#
# Runs `jfd3_bench --rss-only` (load the model, one frame) on one thread under callgrind and sums
# the inclusive instruction count (Ir) of each stage's entry function. One thread, because
# callgrind charges work done on pool threads to the worker loop and not to the stage that asked
# for it. The counts repeat exactly from run to run with the same build and input; --baseline
# prints each stage's ratio against an earlier --json. Needs the workspace built (jfd3_bench,
# jfd3_golden) and valgrind (scripts/debian-packages.txt).
source "$(dirname "$0")/common.sh"

size=512x640
model="$JFD3_WS/build/jfd3_ros/golden/reference_model.safetensors"
json_out="" baseline=""
bench="$JFD3_WS/devel/lib/jfd3_ros/jfd3_bench"  # --bench: another build's, e.g. an older one
while [ $# -gt 0 ]; do
  case "$1" in
    --size) size="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    --json) json_out="$2"; shift 2 ;;
    --baseline) baseline="$2"; shift 2 ;;
    --bench) bench="$2"; shift 2 ;;
    *) echo "usage: $0 [--size HxW] [--model FILE] [--json OUT] [--baseline JSON] [--bench BIN]" >&2
       exit 2 ;;
  esac
done
[ -x "$bench" ] || { log "$bench missing: build jfd3_bench first"; exit 1; }
command -v valgrind >/dev/null || { log "valgrind missing (scripts/debian-packages.txt)"; exit 1; }
out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

valgrind --tool=callgrind --callgrind-out-file="$out/cg.out" \
  "$bench" --rss-only --model "$model" --size "$size" --threads 1 --runs 1 >"$out/run.log" 2>&1 ||
  { cat "$out/run.log" >&2; exit 1; }
callgrind_annotate --inclusive=yes --threshold=100 --auto=no "$out/cg.out" >"$out/annotate.txt"

# Stage = the functions whose inclusive counts it sums (names as callgrind_annotate prints them).
/usr/bin/python3 - "$out/annotate.txt" "$size" "$json_out" "$baseline" <<'EOF'
import json, re, sys
annotate, size, json_out, baseline = sys.argv[1:5]
stages = [
    ("preprocess", ["jfd3::Preprocessor::run("]),
    ("fdd", ["jfd3::Fdd::forward("]),
    ("stem+fsgm", ["jfd3::HgnetStem::forward(", "jfd3::Fsgm::forward("]),
    ("backbone", ["jfd3::HgnetStages::forward("]),
    ("encoder", ["jfd3::HybridEncoder::forward("]),
    ("decoder", ["jfd3::DfineDecoder::forward("]),
    ("postprocess", ["jfd3::postprocess("]),
    # The frame is the first of its size, so it also sizes the buffers and packs the GEMMs'
    # weights (Conv2d::prepare): counted inside the frame, shown apart.
    ("prepare (in the frame)", ["jfd3::Jfd3Model::prepare("]),
    ("frame (Detector::detect)", ["jfd3::Detector::detect("]),
]
counts = {}
total_program = None
for line in open(annotate):
    m = re.match(r"\s*([\d,]+)\s+(?:\([^)]*\)\s+)?(.*)$", line)
    if not m:
        continue
    ir = int(m.group(1).replace(",", ""))
    name = m.group(2)
    if "PROGRAM TOTALS" in name:
        total_program = ir
    for stage, prefixes in stages:
        for p in prefixes:
            # One line per function (all its callers merged); keep the largest if listed twice.
            if p in name:
                counts.setdefault(stage, {})[p] = max(counts.get(stage, {}).get(p, 0), ir)
result = {s: sum(counts.get(s, {}).values()) for s, _ in stages}
base = json.load(open(baseline))["stages_ir"] if baseline else None
print(f"callgrind, {size}, 1 thread, one frame (instructions, millions)")
for s, _ in stages:
    line = f"  {s:26s} {result[s] / 1e6:12.1f}"
    if base and base.get(s):
        line += f"   x{result[s] / base[s]:.3f} vs baseline"
    print(line)
if total_program:
    print(f"  {'process total (incl. load)':26s} {total_program / 1e6:12.1f}")
missing = [s for s in result if result[s] == 0]
if missing:
    sys.exit(f"no count for {missing}: function names changed? see callgrind_annotate output")
if json_out:
    json.dump({"size": size, "threads": 1, "stages_ir": result, "process_ir": total_program},
              open(json_out, "w"), indent=1)
EOF
