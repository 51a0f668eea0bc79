#!/usr/bin/env bash
# Runs every test of jfd3_ros on this machine from nothing: installs the Debian packages it needs,
# builds the catkin workspace under build/, runs the C++ gtests and the rostests (catkin), then the
# Python tests of training/, and prints one line "N passed, N failed" over all of them.
# Exit status: 0 only if every test passed and at least one ran.
source "$(dirname "$0")/common.sh"

jfd3_install_deps
# CI builds warning-free or not at all.
jfd3_build -DJFD3_WERROR=ON
results="$JFD3_WS/build/test_results"
rm -rf "$results"
mkdir -p "$results/jfd3_ros"

log "C++ and ROS tests (catkin_make run_tests)"
# Test binaries (and the golden tensors) build in parallel; the tests then run one at a time.
# run_tests exits 0 even when tests fail; the XML results are what count (read below).
(cd "$JFD3_WS" && catkin_make tests -j"$JFD3_JOBS")
(cd "$JFD3_WS" && catkin_make run_tests -j1) || log "catkin_make run_tests returned $?"

log "Python tests (training/)"
(cd "$JFD3_ROOT/training" && "$JFD3_PYTHON" -m pytest -q -p no:cacheprovider \
   --junitxml="$results/jfd3_ros/pytest-training.xml" tests) || log "pytest returned $?"

# >>> reliability (issue 8)
# The libFuzzer targets (deterministic: fixed seed and run count, about a minute of fuzzing) and
# the ROS-free gtests under ASan+UBSan in a workspace of their own (docs/reliability.md). Both
# write JUnit XML into $results/jfd3_ros/, counted below; their own exit status is only logged.
# The soak and fault rostests run with the other rostests above.
# A workspace other than the default gets its fuzz and sanitizer builds beside it, not in build/.
if [ "$JFD3_WS" != "$JFD3_ROOT/build/ws" ]; then
  export JFD3_FUZZ_BUILD="${JFD3_FUZZ_BUILD:-${JFD3_WS}_fuzz}" JFD3_ASAN_WS="${JFD3_ASAN_WS:-${JFD3_WS}_asan}"
fi
# A script that stopped before writing any result is one failed test, so that it is counted.
reliability_failed() {  # name pattern
  log "$1 returned non-zero"
  compgen -G "$results/jfd3_ros/$2" >/dev/null ||
    printf '<?xml version="1.0"?>\n<testsuite name="%s" tests="1" failures="1"><testcase classname="%s" name="script" status="run"><failure message="%s stopped before writing results"/></testcase></testsuite>\n' \
      "$1" "$1" "$1" >"$results/jfd3_ros/$1-script.xml"
}
log "fuzzing (scripts/fuzz.sh, CI run)"
bash "$JFD3_ROOT/scripts/fuzz.sh" "$results" || reliability_failed fuzz 'fuzz.xml'
log "sanitizer suite (scripts/sanitize.sh)"
bash "$JFD3_ROOT/scripts/sanitize.sh" "$results" || reliability_failed sanitize 'asan-*.xml'
# <<< reliability (issue 8)

"$JFD3_PYTHON" "$JFD3_ROOT/scripts/count_results.py" "$results"
