#!/usr/bin/env bash
# The browser view (server/web/, issue #14) end to end in Debian's headless Chromium, driven by
# playwright-core (npm, pinned in package-lock.json; it never downloads a browser). Installs
# what it needs itself: `apt-get install chromium` (as root) and `npm ci`. Prints `SKIP: …` and
# exits 0 where Chromium, Node or the npm registry cannot be had.
# Artefacts (screenshots, server logs): $SDPGD_ARTIFACTS/browser-*.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
skip() { echo "SKIP: browser: $*"; exit 0; }

if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "browser: installing Debian's chromium (log: $SDPGD_ARTIFACTS/browser-apt.log)"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >"$SDPGD_ARTIFACTS/browser-apt.log" 2>&1 \
      || skip "apt-get install chromium failed (see $SDPGD_ARTIFACTS/browser-apt.log)"
  else
    skip "no /usr/bin/chromium, and apt-get needs root to install it"
  fi
fi
command -v node >/dev/null && command -v npm >/dev/null || skip "Node.js and npm are not installed"
node -e 'process.exit(Number(process.versions.node.split(".")[0]) >= 20 ? 0 : 1)' || skip "Node.js $(node --version) is older than 20 (playwright-core needs 20+)"
# npm ci once per lock file (the stamp is the lock file it installed).
if ! cmp -s "$here/package-lock.json" "$here/node_modules/.sdpgd-installed-lock"; then
  if ! (cd "$here" && npm ci --no-audit --no-fund --loglevel=error >"$SDPGD_ARTIFACTS/browser-npm.log" 2>&1); then
    if npm ping >/dev/null 2>&1; then echo "browser: npm ci failed:"; cat "$SDPGD_ARTIFACTS/browser-npm.log"; exit 1; fi
    skip "the npm registry is unreachable (npm ci failed; see $SDPGD_ARTIFACTS/browser-npm.log)"
  fi
  cp "$here/package-lock.json" "$here/node_modules/.sdpgd-installed-lock"
fi

source "$SDPGD_REPO/tests/lib/server.sh"
work=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-browser-XXXXXX")
trap 'stop_server; rm -rf "$work"' EXIT

# Runs: a short simulated straight run (with ground truth) for the jobs the page draws, and a
# long one whose solve takes long enough to be cancelled and to outlive a server restart.
"$SDPGD_CLIENT_BIN" simulate --distortion 4 --noise 0.05 --seed 7 --duration 40 -o "$work/run.json" >/dev/null
"$SDPGD_CLIENT_BIN" simulate --distortion 6 --noise 0.1 --seed 8 --duration 1800 -o "$work/slow.json" >/dev/null
# A slow job: the long run, SDP warm start, posterior, no early stop.
slow_job='{"inputs":{"run":"RUN"},"settings":{"posterior":true}}'
recording=""
# A real recording to upload: the repository's fixtures, else a thesis bag from ../shared (read
# in place, never copied).
for f in "$SDPGD_REPO"/tests/fixtures/recordings/*.mcap "$SDPGD_REPO"/tests/fixtures/recordings/*.bag \
         "$SDPGD_REPO"/../shared/data/thesis-runs/S0.22_D10_R0.5_D0_Test1.bag; do
  [ -f "$f" ] && { recording=$f; break; }
done

token=browser-test-token
start_server SDPGD_AUTH_TOKEN=$token SDPGD_WORKERS=1
token_http=$SDPGD_HTTP
start_server SDPGD_WORKERS=1 SDPGD_SHUTDOWN_GRACE_S=1
echo "browser: chromium $(/usr/bin/chromium --version 2>/dev/null | awk '{print $2}'), server $SDPGD_HTTP (token server $token_http)"
SDPGD_TOKEN_HTTP=$token_http SDPGD_TOKEN=$token SDPGD_DATA="$SDPGD_SERVER_DIR/data" \
  RUN_JSON="$work/run.json" SLOW_RUN_JSON="$work/slow.json" SLOW_JOB_BODY="$slow_job" RECORDING="$recording" \
  node "$here/e2e.mjs"
