#!/usr/bin/env bash
# The long soak of the detector nodelet (issue 8, docs/reliability.md): test/ros/soak.test with
# 320x256 mono8 frames at 30 Hz and then at 100 Hz, DURATION seconds each (default 600), on the
# built workspace JFD3_WS (build it first: scripts/test.sh, or jfd3_build test_ros_reliability).
# Prints one line of figures per rate (frames sent/received/processed/dropped, stamp-to-publish
# p50/p95/max, RSS and its slope after the warm-up) and appends them to SUMMARY_FILE.
#
#   scripts/soak.sh [DURATION] [SUMMARY_FILE]      e.g. scripts/soak.sh 600 /tmp/soak.txt
# Extra roslaunch args after them go to soak.test (width:=640 height:=512 threads:=2 ...).
# Exit status: rostest's (0 only if both rates passed their checks).
source "$(dirname "$0")/common.sh"

duration="${1:-600}"
summary="${2:-$JFD3_WS/soak_summary.txt}"
shift $(($# > 2 ? 2 : $#))
jfd3_source_ws
# Both rates, the warm-up and the final checks, with room to spare.
limit=$((2 * duration + 300))
log "soak: 2 x ${duration} s, figures to $summary"
rostest --text jfd3_ros soak.test duration:="$duration" time_limit:="$limit" \
  summary_file:="$summary" "$@"
