#!/usr/bin/env bash
# The gRPC API as a Python user sees it: stubs generated from proto/sdpgd.proto by grpcio-tools
# (PyPI, pinned), the standard health and reflection clients (grpcio-health-checking,
# grpcio-reflection), driving a live server end to end (tests/grpc/grpc_flow.py): health,
# reflection v1alpha, processes, runs (unary and client-streamed upload), execute, the event
# stream to its end and resumed, results, grid image, cancel/delete, and the error codes with
# their `x-field` metadata; once without and once with a bearer token.
# Prints `SKIP: …` and exits 0 where Python or PyPI cannot be had.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$SDPGD_REPO/tests/lib/python.sh"
source "$SDPGD_REPO/tests/lib/server.sh"
python_env grpcio==1.76.0 grpcio-tools==1.76.0 grpcio-health-checking==1.76.0 grpcio-reflection==1.76.0 \
  || { echo "SKIP: grpc: Python with grpcio 1.76.0 cannot be had here"; exit 0; }
work=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-grpc-XXXXXX")
trap 'stop_server; rm -rf "$work"' EXIT
"$SDPGD_PY" -m grpc_tools.protoc -I "$SDPGD_REPO/proto/proto" --python_out="$work" --grpc_python_out="$work" \
  "$SDPGD_REPO/proto/proto/sdpgd.proto"
"$SDPGD_CLIENT_BIN" simulate --distortion 4 --noise 0.05 --seed 5 --duration 30 -o "$work/run.json" >/dev/null

start_server SDPGD_WORKERS=1
PYTHONPATH="$work" "$SDPGD_PY" "$here/grpc_flow.py" "$SDPGD_GRPC" "$work/run.json"
stop_server

start_server SDPGD_AUTH_TOKEN=grpc-suite-token SDPGD_WORKERS=1
PYTHONPATH="$work" "$SDPGD_PY" "$here/grpc_flow.py" "$SDPGD_GRPC" "$work/run.json" grpc-suite-token
