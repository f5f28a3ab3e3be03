#!/usr/bin/env bash
# The test suite: installs what it needs (OpenBLAS), then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export OPENBLAS_NUM_THREADS=1
cargo test --workspace --no-fail-fast "$@"
