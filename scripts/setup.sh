#!/usr/bin/env bash
# Installs the Debian packages jfd3_ros needs (idempotent; apt-get update only when something is
# missing) and builds the catkin workspace under build/ws.
source "$(dirname "$0")/common.sh"
jfd3_install_deps
jfd3_build "$@"
log "built; run 'source $JFD3_WS/devel/setup.bash' (with PATH=/usr/bin:\$PATH) to use it"
