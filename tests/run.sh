#!/usr/bin/env bash
# System tests: suites that drive the built binaries from outside, with clients nobody on this
# project wrote (OWSLib, schemathesis, grpcio, GDAL, Chromium, ...).
#
# Every suite is a folder `tests/<suite>/` with a `run.sh`. This script builds the binaries once
# (debug profile, the one `cargo test --workspace` already built: `--workspace` keeps the same feature set, so nothing is rebuilt), then runs each suite (all of them, or the
# ones named on the command line) and fails at the end if any suite failed. A suite gets:
#   SDPGD_SERVER_BIN  path of sdpgd-server     SDPGD_CLIENT_BIN  path of the sdpgd client
#   SDPGD_REPO        repository root          SDPGD_ARTIFACTS   a folder for screenshots, logs
# and sources `tests/lib/*.sh` for the shared helpers (start a server on port 0, a Python venv).
# A suite that cannot run here (no Python, no Chromium) prints `SKIP: <why>` and exits 0.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
cargo build -q --workspace --bins
target=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
export SDPGD_SERVER_BIN="$target/debug/sdpgd-server" SDPGD_CLIENT_BIN="$target/debug/sdpgd" SDPGD_REPO="$repo"
export SDPGD_ARTIFACTS="${SDPGD_ARTIFACTS:-$target/system-tests}"
export OPENBLAS_NUM_THREADS=1
mkdir -p "$SDPGD_ARTIFACTS"

if [ "$#" -gt 0 ]; then suites=("$@"); else
  suites=()
  for d in tests/*/; do d=${d%/}; s=${d#tests/}; [ "$s" = lib ] && continue; [ -f "$d/run.sh" ] && suites+=("$s"); done
fi
if [ "${#suites[@]}" -eq 0 ]; then echo "tests/run.sh: no suites"; exit 0; fi

failed=()
for s in "${suites[@]}"; do
  echo "== system suite: $s"
  start=$(date +%s)
  if bash "tests/$s/run.sh"; then echo "== $s: ok ($(( $(date +%s) - start )) s)"; else echo "== $s: FAILED ($(( $(date +%s) - start )) s)"; failed+=("$s"); fi
done
if [ "${#failed[@]}" -gt 0 ]; then echo "system suites failed: ${failed[*]}"; exit 1; fi
echo "system suites passed: ${suites[*]}"
