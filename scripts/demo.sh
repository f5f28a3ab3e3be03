#!/usr/bin/env bash
# The end-to-end demo on the embedded default (no external services): starts an in-process
# server with its SQLite store, simulates a short survey, runs SDP-GD and the sonar-SLAM
# baseline through the service, prints the accuracy table and writes ./demo-out.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export OPENBLAS_NUM_THREADS=1
cargo run -q -p sdpgd-client --bin sdpgd -- demo "$@"
