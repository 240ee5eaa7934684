#!/usr/bin/env bash
# The whole test suite, on a fresh Debian/Ubuntu machine: installs what the tests need (Debian
# packages, the Python readers used as independent checks), then runs every test of the
# workspace. `.ci/run` calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."

. tests/apt-install.sh

# Debian packages: rtklib (str2str, a real NTRIP caster for the u-blox tests), Python with venv.
missing=()
command -v str2str >/dev/null 2>&1 || missing+=(rtklib)
command -v python3 >/dev/null 2>&1 || missing+=(python3)
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || missing+=(python3-venv)
# The web console's browser test: Debian's chromium, driven by playwright-core on node.
[ -x /usr/bin/chromium ] || missing+=(chromium)
command -v node >/dev/null 2>&1 || missing+=(nodejs)
command -v npm >/dev/null 2>&1 || missing+=(npm)
# libsdformat parses the Gazebo model `sensorbox mesh --gazebo` writes (tests/mapping.rs).
pkg-config --exists sdformat12 2>/dev/null || missing+=(libsdformat-dev pkg-config)
command -v g++ >/dev/null 2>&1 || missing+=(g++)
# Slurm and munge: tests/batch.rs starts a one-node cluster with tests/slurm/start.sh (its own
# munge key and slurm.conf under a temporary folder) and stops it with tests/slurm/stop.sh.
[ -x /usr/sbin/slurmctld ] && [ -x /usr/sbin/slurmd ] || missing+=(slurm-wlm)
[ -x /usr/sbin/munged ] || missing+=(munge)
apt_install ${missing[@]+"${missing[@]}"}

# Independent ROS 2 / MCAP readers, pinned to the versions the format was checked with
# (../shared/reference/mcap-ros2.md), in a private virtual environment.
venv=target/test-venv
if [ ! -x "$venv/bin/python3" ]; then python3 -m venv "$venv"; fi
"$venv/bin/python3" -m pip install --quiet --disable-pip-version-check \
  mcap==1.6.0 mcap-ros2-support==0.6.0 rosbags==0.11.9 websockets==15.0.1 \
  plyfile==1.1.5 laspy==2.7.0 lazrs==0.8.2 numpy==2.4.6
# playwright-core only (no browser download: it drives /usr/bin/chromium), from the lock file.
[ -d tests/browser/node_modules/playwright-core ] || (cd tests/browser && npm ci --no-audit --no-fund --quiet)
export PATH="$PWD/$venv/bin:$PATH"

# A test that cannot run (no shared test data beside the workspace, a missing checker) skips and
# appends a line to the skip log, printed with a count at the end; with
# SENSORBOX_REQUIRE_TEST_DATA=1 (.ci/run sets it) it fails instead (tests/support).
export SENSORBOX_SKIP_LOG="$PWD/target/test-skips.log"
mkdir -p target && : > "$SENSORBOX_SKIP_LOG"
report_skips() {
  local n; n=$(wc -l < "$SENSORBOX_SKIP_LOG")
  if [ "$n" -gt 0 ]; then
    echo "skipped checks ($n; see tests/support for SENSORBOX_TEST_DATA and SENSORBOX_REQUIRE_TEST_DATA):"
    sed 's/^/  /' "$SENSORBOX_SKIP_LOG"
  else
    echo "skipped checks: none"
  fi
}
trap report_skips EXIT
# librealsense2 runtimes built from the PyPI wheels, and pyrealsense2 in the test venv: the
# synthetic .bag recordings of tests/realsense.rs (import-bag, every build) are written with it,
# before the main test run.
tests/setup-realsense.sh 2.53.1 2.56.5
rs() { local d="$PWD/target/realsense-sdk/$1/lib"; shift; env PKG_CONFIG_PATH="$d/pkgconfig" LD_LIBRARY_PATH="$d" "$@"; }
# One build of the whole workspace as the box runs it: the Foxglove server (feature `foxglove`)
# and the cameras (feature `realsense`, on librealsense 2.53.1, the T265-capable runtime, via the
# rs2_create_context shim), so that the SDK's bag-playback tests of tests/realsense.rs and of the
# driver crate run in the same pass (building the workspace a second time for them took a
# tenth of CI's time).
rs 2.53.1 cargo test --workspace --locked --features sensorbox/foxglove,sensorbox/realsense "$@"

# The default build (no SDK: what `cargo run --release -- demo` builds) differs only where a
# d435/t265 device is "not in this build": type-checked, so a change that breaks it fails here
# (half a minute; building it too would cost a whole workspace build).
cargo check --locked -p sensorbox --bins

# The driver crate again on 2.56.5, the newest runtime (the change of PKG_CONFIG_PATH rebuilds
# realsense-sys and the crate against it; the tests assert which runtime they ran on).
rs 2.56.5 cargo test --locked -p sensorbox-realsense --features sdk
