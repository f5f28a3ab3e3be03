#!/usr/bin/env bash
# Recordings written by third-party tools, imported by `sdpgd import` and compared value by value
# with the original: a thesis ROS1 bag (../shared/data/thesis-runs/) rewritten by rosbags (reader)
# and the mcap writer (PyPI, pinned) as ROS 1 inside MCAP (profile `ros1`, `ros1msg` schemas, as
# `mcap convert` writes it), that MCAP zstd-compressed as a whole file (`.mcap.zstd`, zstandard),
# the bag bzip2-compressed as a whole, the MCAP inside a ROS 2 bag directory (metadata.yaml +
# storage file), the bag converted by `rosbags-convert` into a ROS 2 bag with sqlite3 storage
# (with its message definitions); and the refusals that must name the format and what to do
# (gzip, a ROS 2 sqlite3 `.db3` recorded before Iron, without definitions, a directory that is no
# bag). The recordings are made at test time in a
# temporary folder: nothing from ../shared is copied into the repository.
# Prints `SKIP: …` and exits 0 without Python / PyPI or without ../shared.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$SDPGD_REPO/tests/lib/python.sh"
bag="$SDPGD_REPO/../shared/data/thesis-runs/S0.22_D10_R0.5_D4_Test1.bag"
[ -f "$bag" ] || { echo "SKIP: recordings: $bag not found (../shared is not beside the checkout)"; exit 0; }
python_env rosbags==0.11.9 mcap==1.6.0 zstandard==0.26.0 || { echo "SKIP: recordings: Python with rosbags / mcap cannot be had here"; exit 0; }
work=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-recordings-XXXXXX")
trap 'rm -rf "$work"' EXIT
"$SDPGD_PY" "$here/make_recordings.py" "$bag" "$work"
"$SDPGD_PY" "$here/check_imports.py" "$SDPGD_CLIENT_BIN" "$work"
