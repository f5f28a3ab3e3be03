#!/usr/bin/env bash
# The test suite: installs what it needs (OpenBLAS), runs every test of the workspace, then the
# system suites in tests/ (the built binaries driven from outside with third-party clients).
# Arguments go to `cargo test`. Set SDPGD_SKIP_SYSTEM=1 to run only the cargo tests.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export OPENBLAS_NUM_THREADS=1
status=0
cargo test --workspace --no-fail-fast "$@" || status=$?
if [ "${SDPGD_SKIP_SYSTEM:-0}" != 1 ]; then
  tests/run.sh || status=$?
fi
exit "$status"
