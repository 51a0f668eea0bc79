#!/usr/bin/env bash
# Builds the libFuzzer targets of fuzz/ (clang, ASan + UBSan) and runs each for a while
# (issue 8, fuzz/README.md, docs/reliability.md).
#
#   scripts/fuzz.sh [RESULTS_DIR] [--seconds S] [--long S] [--target NAME]... [--no-build]
#
#   (default)     the CI run: deterministic, a fixed number of executions per target from a fixed
#                 seed (-seed=1 -runs=N, N below; about a minute in all on 2 cores), so the same
#                 commit always fuzzes the same inputs and a CI failure is never a chance find
#   --seconds S   every target for S seconds, randomly seeded
#   --long S      the long run: S seconds per target, inputs up to 64 KiB (CI: 4 KiB), and
#                 the grown corpus is kept for the next long run
#   --target T    only target T (repeatable), e.g. --target coco_gt
#   --no-build    use the binaries already in build/fuzz
#
# Each target first replays its regression seeds (fuzz/corpus/<target>/regression-*) whole, then
# fuzzes from its committed seeds (fuzz/corpus/<target>/); a long run also from the corpus
# earlier long runs grew in build/fuzz/corpus/<target>/ (libFuzzer adds new inputs there, never
# to the repository). A crash, sanitizer report, leak, timeout (> 10 s for one input) or
# out-of-memory (> 2 GiB) stops that target; the input is saved as
# build/fuzz/artifacts/<target>/crash-* (or leak-, timeout-, oom-), with the report in
# build/fuzz/logs/<target>.log. Reproduce with
#   build/fuzz/fuzz_<target> build/fuzz/artifacts/<target>/crash-...
# Results: RESULTS_DIR/jfd3_ros/fuzz.xml (default RESULTS_DIR: build/fuzz/test_results), one
# JUnit testcase per target, failed if the target found anything. Prints executions per target.
# Exit status: 0 only if every target ran clean.
source "$(dirname "$0")/common.sh"

results_root=""
seconds=0  # 0: the deterministic CI run
long=0
only=()
build=1
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds="$2"; shift 2 ;;
    --long) seconds="$2"; long=1; shift 2 ;;
    --target) only+=("$2"); shift 2 ;;
    --no-build) build=0; shift ;;
    -h|--help) sed -n '2,/^# Exit status/p' "$0"; exit 0 ;;
    -*) echo "fuzz.sh: unknown option $1" >&2; exit 2 ;;
    *) results_root="$1"; shift ;;
  esac
done

fuzz_src="$JFD3_ROOT/fuzz"
fuzz_build="${JFD3_FUZZ_BUILD:-$JFD3_ROOT/build/fuzz}"
[ -n "$results_root" ] || results_root="$fuzz_build/test_results"
mkdir -p "$results_root/jfd3_ros"
results_root="$(cd "$results_root" && pwd)"
xml="$results_root/jfd3_ros/fuzz.xml"

# Every fuzz/fuzz_<target>.cpp is a target.
targets=()
for src in "$fuzz_src"/fuzz_*.cpp; do
  name="$(basename "$src" .cpp)"
  targets+=("${name#fuzz_}")
done
if [ ${#only[@]} -gt 0 ]; then
  for t in "${only[@]}"; do
    [ -f "$fuzz_src/fuzz_$t.cpp" ] || { echo "fuzz.sh: no target $t" >&2; exit 2; }
  done
  targets=("${only[@]}")
fi

# JUnit: one testcase per target.
xml_escape() { sed -e 's/&/\&amp;/g' -e 's/</\&lt;/g' -e 's/>/\&gt;/g' -e 's/"/\&quot;/g'; }
declare -A verdict detail
write_xml() {
  local failures=0 t
  for t in "${targets[@]}"; do [ "${verdict[$t]:-failed}" = passed ] || failures=$((failures + 1)); done
  {
    echo '<?xml version="1.0" encoding="UTF-8"?>'
    echo "<testsuite name=\"fuzz\" tests=\"${#targets[@]}\" failures=\"$failures\" errors=\"0\">"
    for t in "${targets[@]}"; do
      local msg
      msg="$(printf '%s' "${detail[$t]:-not run}" | xml_escape)"
      if [ "${verdict[$t]:-failed}" = passed ]; then
        echo "  <testcase classname=\"fuzz\" name=\"$t\" status=\"run\"><system-out>$msg</system-out></testcase>"
      else
        echo "  <testcase classname=\"fuzz\" name=\"$t\" status=\"run\"><failure message=\"$msg\">$msg</failure></testcase>"
      fi
    done
    echo '</testsuite>'
  } >"$xml"
}

if [ "$build" = 1 ]; then
  jfd3_install_deps
  log "building ${#targets[@]} fuzz targets in $fuzz_build (clang, -j$JFD3_JOBS)"
  build_start=$SECONDS
  mkdir -p "$fuzz_build"
  # Ninja builds the named targets as one parallel graph (make would build them one by one); a
  # folder configured for make is reconfigured (its corpus and artifacts stay).
  if [ -f "$fuzz_build/CMakeCache.txt" ] && [ ! -f "$fuzz_build/build.ninja" ]; then
    rm -rf "$fuzz_build/CMakeCache.txt" "$fuzz_build/CMakeFiles"
  fi
  target_args=()
  for t in "${targets[@]}"; do target_args+=(--target "fuzz_$t"); done
  if ! { cmake -S "$fuzz_src" -B "$fuzz_build" -G Ninja -DCMAKE_CXX_COMPILER=clang++ \
           >"$fuzz_build/configure.log" 2>&1 &&
         cmake --build "$fuzz_build" -j"$JFD3_JOBS" "${target_args[@]}"; }; then
    for t in "${targets[@]}"; do verdict[$t]=failed; detail[$t]="fuzz target build failed"; done
    write_xml
    log "fuzz build failed (configure log: $fuzz_build/configure.log)"
    exit 1
  fi
  log "fuzz build took $((SECONDS - build_start)) s"
fi

# Inputs: 4 KiB in the short run (libFuzzer's default), 64 KiB in the long one.
max_len=4096
[ "$long" = 1 ] && max_len=65536
export ASAN_OPTIONS="detect_leaks=1:halt_on_error=1:abort_on_error=1:symbolize=1:\
allocator_may_return_null=1:detect_stack_use_after_return=1"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1"
export LSAN_OPTIONS="suppressions=$fuzz_src/lsan.supp:print_suppressions=0"
export ASAN_SYMBOLIZER_PATH="${ASAN_SYMBOLIZER_PATH:-$(command -v llvm-symbolizer || true)}"
[ -n "$ASAN_SYMBOLIZER_PATH" ] || unset ASAN_SYMBOLIZER_PATH

# CI executions per target: about 8 s each at the rates measured on a quiet 2-core machine
# (docs/reliability.md), so that a loaded CI machine still finishes in a few minutes.
ci_runs_of() {
  case "$1" in
    safetensors) echo 60000 ;;
    model_load) echo 16000 ;;
    coco_gt) echo 10000 ;;
    coco_results) echo 14000 ;;
    blur_labels) echo 10000 ;;
    preprocess) echo 1500 ;;
    frame_conversion) echo 8000 ;;
    *) echo 5000 ;;
  esac
}

dict_of() {
  case "$1" in
    safetensors|model_load) echo "$fuzz_src/safetensors.dict" ;;
    coco_gt|coco_results|blur_labels) echo "$fuzz_src/json.dict" ;;
  esac
}

failed=0
total_execs=0
printf '%-18s %8s %12s %10s %8s  %s\n' target seconds executions exec/s corpus verdict >&2
for t in "${targets[@]}"; do
  bin="$fuzz_build/fuzz_$t"
  # Long runs grow build/fuzz/corpus/<target> from run to run; short runs start from the seeds
  # alone, in a folder emptied each time, so that a local CI run does not drift from a clean one.
  work="$fuzz_build/corpus/$t"
  [ "$long" = 1 ] || work="$fuzz_build/ci_corpus/$t"
  artifacts="$fuzz_build/artifacts/$t"
  logf="$fuzz_build/logs/$t.log"
  mkdir -p "$work" "$artifacts" "$(dirname "$logf")"
  [ "$long" = 1 ] || { rm -rf "$work"; mkdir -p "$work"; }
  args=(-timeout=10 -rss_limit_mb=2048 -malloc_limit_mb=2048
        -max_len="$max_len" -print_final_stats=1 -artifact_prefix="$artifacts/")
  if [ "$seconds" -gt 0 ]; then
    args+=(-max_total_time="$seconds")
    backstop=$((seconds + 120))
  else
    # The fixed seed and run count make the CI run repeat itself exactly: the corpus folder
    # starts empty, the seeds are the committed ones, and libFuzzer runs single-threaded.
    args+=(-seed=1 -runs="$(ci_runs_of "$t")")
    backstop=600
  fi
  dict="$(dict_of "$t")"
  [ -z "$dict" ] || args+=(-dict="$dict")
  touch "$logf.start"
  t0=$SECONDS
  rc=0
  # First the regression seeds, each run once whole: the fuzzing run below reads its corpus
  # cut to -max_len bytes, which can hide a regression that needs a long input.
  regressions=("$fuzz_src/corpus/$t"/regression-*)
  if [ -e "${regressions[0]}" ]; then
    "$bin" -timeout=30 -rss_limit_mb=2048 -artifact_prefix="$artifacts/" "${regressions[@]}" \
      >"$logf" 2>&1 || rc=$?
  fi
  # The wall limit is a backstop for a target that stops responding to -max_total_time.
  [ "$rc" -ne 0 ] ||
    timeout --kill-after=10 "$backstop" "$bin" "${args[@]}" "$work" "$fuzz_src/corpus/$t" \
      >"$logf" 2>&1 || rc=$?
  dt=$((SECONDS - t0))
  execs="$(sed -n 's/^stat::number_of_executed_units: *//p' "$logf" | tail -1)"
  rate="$(sed -n 's/^stat::average_exec_per_sec: *//p' "$logf" | tail -1)"
  corpus="$(find "$work" -type f | wc -l)"
  if [ "$rc" -eq 0 ] && ! grep -q -E '^==[0-9]+==ERROR|runtime error:|^SUMMARY: ' "$logf"; then
    verdict[$t]=passed
    detail[$t]="${execs:-?} executions in ${dt} s (${rate:-?}/s), corpus $corpus"
    v=ok
  else
    failed=$((failed + 1))
    verdict[$t]=failed
    what="$(grep -m 1 -E 'ERROR: (AddressSanitizer|LeakSanitizer|libFuzzer)|runtime error:|FUZZ_CHECK failed|terminate called' "$logf" || true)"
    # The input: libFuzzer's artifact, or the regression seed that was running.
    input="$(find "$artifacts" -type f -newer "$logf.start" 2>/dev/null | head -1)"
    [ -n "$input" ] || input="$(sed -n 's/^Running: //p' "$logf" | tail -1)"
    detail[$t]="exit $rc after ${execs:-?} executions: ${what:-see log}; input: ${input:-?}; log: $logf"
    v="FAILED: ${what:-exit $rc} (input ${input:-?})"
  fi
  total_execs=$((total_execs + ${execs:-0}))
  printf '%-18s %8d %12s %10s %8d  %s\n' "$t" "$dt" "${execs:-?}" "${rate:-?}" "$corpus" "$v" >&2
done
write_xml
log "fuzzing: ${#targets[@]} targets, $total_execs executions, $failed failed; results in $xml"
echo "$(( ${#targets[@]} - failed )) passed, $failed failed"
[ "$failed" -eq 0 ]
