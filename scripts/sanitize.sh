#!/usr/bin/env bash
# The ROS-free gtest suite (test/engine/ and the data/eval tests) under AddressSanitizer and
# UndefinedBehaviorSanitizer (issue 8, docs/reliability.md).
#
#   scripts/sanitize.sh [RESULTS_DIR]
#
# Builds a separate catkin workspace, build/ws_asan (JFD3_ASAN_WS overrides it), with g++ and
#   -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined
# in RelWithDebInfo (at -O1 -g1), building with ninja only the gtest binaries it runs and what
# they depend on (jfd3_core, jfd3_data, the jfd3_blur/jfd3_eval/jfd3_detect tools, the golden
# tensors: built here, see docs/reliability.md), never the nodelet,
# the messages or the ROS tests. Each test binary runs with sanitizer options that turn any
# report (memory error, leak, undefined behaviour) into a failure, under a time limit.
#
# Results: RESULTS_DIR/jfd3_ros/asan-<test>.xml (gtest's JUnit XML; default RESULTS_DIR is
# build/ws_asan/test_results), so scripts/count_results.py over RESULTS_DIR counts them with
# everything else. A binary that dies before writing its XML, or whose sanitizer report comes
# after the tests (leaks are checked at exit), gets an extra failed testcase
# asan-<test>-exit.xml saying so. The last line is "N passed, N failed" over these tests only.
# Exit status: 0 only if every test passed and at least one ran.
#
# Environment: JFD3_ASAN_FILTER   a gtest filter for every binary (default: all tests, "*")
#              JFD3_ASAN_TIMEOUT  seconds per test binary (default 600)
#              JFD3_ASAN_TESTS    space-separated binaries to run (default: all of them)
source "$(dirname "$0")/common.sh"

results_root="${1:-}"
export JFD3_WS="${JFD3_ASAN_WS:-$JFD3_ROOT/build/ws_asan}"
[ -n "$results_root" ] || results_root="$JFD3_WS/test_results"
mkdir -p "$results_root"
results_root="$(cd "$results_root" && pwd)"
filter="${JFD3_ASAN_FILTER:-*}"
per_test_timeout="${JFD3_ASAN_TIMEOUT:-600}"

# The test binaries: one per test/engine/test_*.cpp (as CMakeLists.txt registers them) and the
# data/eval gtests. ROS tests (test/ros/, the rostests) are not part of this suite.
tests=()
if [ -n "${JFD3_ASAN_TESTS:-}" ]; then
  read -r -a tests <<<"$JFD3_ASAN_TESTS"
else
  for src in "$JFD3_ROOT"/test/engine/test_*.cpp; do tests+=("$(basename "$src" .cpp)"); done
  tests+=(test_coco_eval test_blur test_scr test_data_tools)
fi

# One failed testcase in its own JUnit file (count_results.py counts it as a failure).
write_failure() {  # file classname name message
  local msg
  msg="$(printf '%s' "$4" | sed -e 's/&/\&amp;/g' -e 's/</\&lt;/g' -e 's/>/\&gt;/g' -e 's/"/\&quot;/g')"
  cat >"$1" <<EOF
<?xml version="1.0" encoding="UTF-8"?>
<testsuite name="$2" tests="1" failures="1" errors="0">
  <testcase classname="$2" name="$3" status="run"><failure message="$msg">$msg</failure></testcase>
</testsuite>
EOF
}

jfd3_install_deps

sanitize_flags="-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined"
log "sanitizer build in $JFD3_WS (${#tests[@]} test binaries, -j$JFD3_JOBS)"
build_start=$SECONDS
# Ninja, not make: with make, catkin_make's top-level Makefile is .NOTPARALLEL and builds the
# named targets one after another (one core idle while each test compiles and links); ninja
# builds them as one graph. A workspace configured for make is reconfigured.
if [ -f "$JFD3_WS/build/CMakeCache.txt" ] && [ ! -f "$JFD3_WS/build/build.ninja" ]; then
  rm -rf "$JFD3_WS/build" "$JFD3_WS/devel"
fi
# RelWithDebInfo with -O1 -g1 instead of its -O2 -g: sanitized code compiles twice as slowly
# as plain code, and these two levels take a third off the build (docs/reliability.md); reports
# still name file and line. catkin_make passes the -D options to CMake and the targets to ninja.
# A failed build is a failed test in RESULTS_DIR (CI counts XML, not this script's exit status).
if ! jfd3_build --use-ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
  -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG" \
  -DCMAKE_C_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG" \
  -DCMAKE_CXX_FLAGS="$sanitize_flags" \
  -DCMAKE_C_FLAGS="$sanitize_flags" \
  -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=address,undefined" \
  -DCMAKE_SHARED_LINKER_FLAGS="-fsanitize=address,undefined" \
  -DCMAKE_MODULE_LINKER_FLAGS="-fsanitize=address,undefined" \
  "${tests[@]}"; then
  mkdir -p "$results_root/jfd3_ros"
  write_failure "$results_root/jfd3_ros/asan-build.xml" asan build \
    "the sanitizer build in $JFD3_WS failed (see the output above)"
  log "sanitizer build failed"
  echo "0 passed, 1 failed"
  exit 1
fi
rm -f "$results_root/jfd3_ros/asan-build.xml"  # a failure of an earlier run
build_s=$((SECONDS - build_start))
log "sanitizer build took ${build_s} s"

bin_dir="$JFD3_WS/devel/lib/jfd3_ros"
# Own results first (counted alone below), then copied into RESULTS_DIR/jfd3_ros/.
own="$JFD3_WS/asan_results"
rm -rf "$own"
mkdir -p "$own"

# Any report is fatal and makes the process exit non-zero; reports name source lines.
supp="$JFD3_ROOT/fuzz/lsan.supp"
export ASAN_OPTIONS="detect_leaks=1:halt_on_error=1:abort_on_error=0:exitcode=23:\
check_initialization_order=1:strict_init_order=1:detect_stack_use_after_return=0:\
allocator_may_return_null=0:print_summary=1"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1:exitcode=24"
export LSAN_OPTIONS="suppressions=$supp:print_suppressions=0"
export ASAN_SYMBOLIZER_PATH="${ASAN_SYMBOLIZER_PATH:-$(command -v llvm-symbolizer || true)}"
[ -n "$ASAN_SYMBOLIZER_PATH" ] || unset ASAN_SYMBOLIZER_PATH

run_start=$SECONDS
printf '%-28s %8s %6s  %s\n' binary seconds exit verdict >&2
for t in "${tests[@]}"; do
  xml="$own/asan-$t.xml"
  logf="$own/asan-$t.log"
  if [ ! -x "$bin_dir/$t" ]; then
    write_failure "$xml" "asan.$t" build "$bin_dir/$t was not built"
    printf '%-28s %8s %6s  %s\n' "$t" - - "NOT BUILT" >&2
    continue
  fi
  t0=$SECONDS
  rc=0
  timeout --signal=TERM --kill-after=10 "$per_test_timeout" \
    "$bin_dir/$t" --gtest_filter="$filter" --gtest_output="xml:$xml" >"$logf" 2>&1 || rc=$?
  dt=$((SECONDS - t0))
  verdict=ok
  if [ "$rc" -ne 0 ]; then
    reason="exit status $rc"
    case "$rc" in
      23) reason="AddressSanitizer/LeakSanitizer report (exit 23)" ;;
      24) reason="UndefinedBehaviorSanitizer report (exit 24)" ;;
      124|137) reason="timed out after ${per_test_timeout} s" ;;
      1) reason="test failures (exit 1)" ;;
    esac
    # The sanitizer's own lines, for the failure message and the console.
    report="$(grep -E -m 12 'ERROR: (Address|Leak)Sanitizer|runtime error:|SUMMARY:|#[0-3] 0x' "$logf" || true)"
    if [ ! -s "$xml" ] || [ "$rc" -ne 1 ]; then
      write_failure "$own/asan-$t-exit.xml" "asan.$t" sanitizer_exit "$t: $reason
$report
(full log: $logf)"
    fi
    verdict="FAILED: $reason"
    [ -z "$report" ] || printf '%s\n' "$report" | sed 's/^/    /' >&2
  fi
  printf '%-28s %8d %6d  %s\n' "$t" "$dt" "$rc" "$verdict" >&2
done
run_s=$((SECONDS - run_start))
log "sanitizer test run took ${run_s} s (build ${build_s} s); logs in $own"

mkdir -p "$results_root/jfd3_ros"
cp "$own"/asan-*.xml "$results_root/jfd3_ros/"
"$JFD3_PYTHON" "$JFD3_ROOT/scripts/count_results.py" "$own"
