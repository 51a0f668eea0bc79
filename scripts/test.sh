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

"$JFD3_PYTHON" "$JFD3_ROOT/scripts/count_results.py" "$results"
