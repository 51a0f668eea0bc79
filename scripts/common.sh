# Shared set-up for the scripts in this folder; source it, do not run it.
#
# Why this exists: the `python3` first on PATH here is a pyenv interpreter without Debian's ROS
# modules (catkin_pkg, ament_package, dynamic_reconfigure) or torch. Every catkin/ROS command and
# every training/ command must see Debian's /usr/bin first, so the scripts fix PATH themselves
# instead of asking the user to.

set -euo pipefail

JFD3_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# The catkin workspace lives under build/ (ignored by git, and marked CATKIN_IGNORE so catkin's
# package search from the workspace never descends into itself). JFD3_WS overrides it.
JFD3_WS="${JFD3_WS:-$JFD3_ROOT/build/ws}"
JFD3_PYTHON=/usr/bin/python3
export PATH="/usr/bin:/bin:/usr/sbin:/sbin:$PATH"
export PYTHONPATH="$JFD3_ROOT/training${PYTHONPATH:+:$PYTHONPATH}"
# Test and build jobs on a 2-core machine: more would only thrash.
JFD3_JOBS="${JFD3_JOBS:-$(nproc)}"

log() { printf '[jfd3] %s\n' "$*" >&2; }

# Install every Debian package of scripts/debian-packages.txt that is missing. Idempotent: when
# everything is present it does nothing (no apt-get update, no network).
jfd3_install_deps() {
  local wanted missing=()
  mapfile -t wanted < <(sed -e 's/#.*//' -e '/^[[:space:]]*$/d' "$JFD3_ROOT/scripts/debian-packages.txt")
  for pkg in "${wanted[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
      missing+=("$pkg")
    fi
  done
  if [ ${#missing[@]} -eq 0 ]; then
    log "all ${#wanted[@]} Debian packages present"
    return 0
  fi
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  log "installing ${#missing[@]} Debian packages: ${missing[*]}"
  $sudo apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${missing[@]}"
}

# Create (or refresh) the catkin workspace, then build.
#
# The package in the workspace's src/ is a folder of links to the repository's top-level entries,
# build/ excepted. Linking the repository itself would put the workspace inside its own package,
# and roslaunch/rostest, which search a package's folder recursively for a file, would descend
# build/ws/src/jfd3_ros/build/ws/src/... without end.
jfd3_link_package() {
  local pkg="$JFD3_WS/src/jfd3_ros" entry name
  mkdir -p "$JFD3_WS/src" "$JFD3_ROOT/build"
  touch "$JFD3_ROOT/build/CATKIN_IGNORE"
  [ -L "$pkg" ] && rm "$pkg"  # the layout of older versions of this script
  mkdir -p "$pkg"
  find "$pkg" -mindepth 1 -maxdepth 1 -type l -delete
  for entry in "$JFD3_ROOT"/* "$JFD3_ROOT"/.clang-format; do
    name="$(basename "$entry")"
    [ -e "$entry" ] && [ "$name" != build ] && ln -s "$entry" "$pkg/$name"
  done
  return 0
}

jfd3_build() {
  jfd3_link_package
  log "building in $JFD3_WS"
  (cd "$JFD3_WS" && catkin_make -DCMAKE_BUILD_TYPE=Release -DPYTHON_EXECUTABLE="$JFD3_PYTHON" \
     -j"$JFD3_JOBS" "$@")
}

# Make the workspace's devel space visible (messages, package path) to the current shell.
jfd3_source_ws() {
  set +u
  # shellcheck disable=SC1091
  source "$JFD3_WS/devel/setup.bash"
  set -u
}
