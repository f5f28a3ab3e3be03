# Shared helper for system suites: start `sdpgd-server serve` on port 0 with a fresh data
# directory, wait until it is ready, and stop it on exit.
#
#   source "$SDPGD_REPO/tests/lib/server.sh"
#   start_server [extra env assignments...]     # e.g. start_server SDPGD_AUTH_TOKEN=secret
#   echo "$SDPGD_HTTP" "$SDPGD_GRPC"            # http://127.0.0.1:PORT  and  127.0.0.1:PORT
#   stop_server                                 # also runs on EXIT
#
# The server prints its addresses as one JSON line on stdout; its log goes to
# $SDPGD_ARTIFACTS/<suite>-server-<n>.log.

_sdpgd_servers=()
start_server() {
  local suite dir log out pid line i
  suite=$(basename "$(dirname "${BASH_SOURCE[1]}")")
  dir=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-sys-XXXXXX")
  log="$SDPGD_ARTIFACTS/$suite-server-${#_sdpgd_servers[@]}.log"
  out="$dir/addresses"
  env SDPGD_DATA_DIR="$dir/data" SDPGD_HTTP_ADDR=127.0.0.1:0 SDPGD_GRPC_ADDR=127.0.0.1:0 "$@" \
    "$SDPGD_SERVER_BIN" serve >"$out" 2>"$log" &
  pid=$!
  _sdpgd_servers+=("$pid")
  for i in $(seq 1 300); do
    line=$(head -n 1 "$out" 2>/dev/null || true)
    [ -n "$line" ] && break
    kill -0 "$pid" 2>/dev/null || { echo "sdpgd-server exited at start; log:" >&2; cat "$log" >&2; return 1; }
    sleep 0.1
  done
  [ -n "$line" ] || { echo "sdpgd-server printed no addresses in 30 s" >&2; return 1; }
  SDPGD_HTTP="http://$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["http"])' "$line")"
  SDPGD_GRPC="$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["grpc"])' "$line")"
  SDPGD_SERVER_PID=$pid SDPGD_SERVER_DIR=$dir
  export SDPGD_HTTP SDPGD_GRPC SDPGD_SERVER_PID SDPGD_SERVER_DIR
  for i in $(seq 1 300); do
    curl -fsS "$SDPGD_HTTP/readyz" >/dev/null 2>&1 && return 0
    sleep 0.1
  done
  echo "sdpgd-server at $SDPGD_HTTP not ready in 30 s" >&2; return 1
}
stop_server() {
  local pid
  for pid in "${_sdpgd_servers[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${_sdpgd_servers[@]}"; do wait "$pid" 2>/dev/null || true; done
  _sdpgd_servers=()
}
trap stop_server EXIT
