#!/usr/bin/env bash
# OGC API – Processes as a standard client sees it: OWSLib's `Processes` client (PyPI, pinned)
# drives a live server end to end (tests/api/owslib_flow.py), once without and once with a
# bearer token. Prints `SKIP: …` and exits 0 where Python or PyPI cannot be had.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$SDPGD_REPO/tests/lib/python.sh"
source "$SDPGD_REPO/tests/lib/server.sh"
python_env OWSLib==0.35.0 openapi-spec-validator==0.7.1 || { echo "SKIP: api: Python with OWSLib 0.35.0 cannot be had here"; exit 0; }
work=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-api-XXXXXX")
trap 'stop_server; rm -rf "$work"' EXIT
"$SDPGD_CLIENT_BIN" simulate --distortion 4 --noise 0.05 --seed 3 --duration 30 -o "$work/run.json" >/dev/null

start_server
"$SDPGD_PY" "$here/owslib_flow.py" "$SDPGD_HTTP" "$work/run.json"
stop_server

start_server SDPGD_AUTH_TOKEN=api-suite-token
"$SDPGD_PY" "$here/owslib_flow.py" "$SDPGD_HTTP" "$work/run.json" api-suite-token
