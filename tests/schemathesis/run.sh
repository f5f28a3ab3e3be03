#!/usr/bin/env bash
# The OpenAPI document against the live server: schemathesis (PyPI, pinned) generates requests
# from /openapi.json and runs all its checks (status codes, content types, response schemas,
# negative data rejection, positive data acceptance, auth, …), a bounded number of examples per
# operation, with the bearer token; any finding fails the suite. Not run without the token: its
# auth fuzzing then sends Authorization values that hyper refuses as malformed HTTP (an empty 400
# before the application sees the request), which schemathesis reports as undocumented. The
# token semantics are tested in server/tests/api.rs instead (every secured operation 401 without
# it, undeclared methods 405 with or without it).
# (positive_data_acceptance excluded, see below; two stateful checks off for the run's model
# sub-resource, see schemathesis.toml.) Prints `SKIP: …` and exits 0 where Python or PyPI cannot be had.
# Runtime bound: SDPGD_SCHEMATHESIS_EXAMPLES (default 25) examples per operation and phase.
set -euo pipefail
source "$SDPGD_REPO/tests/lib/python.sh"
source "$SDPGD_REPO/tests/lib/server.sh"
# hypothesis pinned: hypothesis-jsonschema 0.23 uses conjecture.utils.many, gone in later hypothesis.
python_env schemathesis==4.3.2 hypothesis==6.140.2 || { echo "SKIP: schemathesis: Python with schemathesis 4.3.2 cannot be had here"; exit 0; }
examples=${SDPGD_SCHEMATHESIS_EXAMPLES:-25}
st="$(dirname "$SDPGD_PY")/schemathesis"
token=schemathesis-token
# Small limits so that 413 and 429 are reachable; one worker, so jobs queue.
start_server SDPGD_AUTH_TOKEN=$token SDPGD_MAX_BODY_BYTES=262144 SDPGD_WORKERS=1 SDPGD_MAX_QUEUED=8

# positive_data_acceptance is excluded: a schema-valid body is not necessarily a solvable request
# (an inline problem's matrices must agree in n_T, n_x, n_y; runs must exist), which JSON Schema
# cannot say; every other check runs. Hypothesis' `too_slow` and `filter_too_much` health checks
# are off: they judge how fast and with how much rejection schemathesis generates inputs on this
# machine (the execute body's schema is large), not the API; at load 8-9 on two cores they failed
# a run each (too_slow in fuzzing, filter_too_much in the stateful phase).
common=(--checks all --exclude-checks positive_data_acceptance -n "$examples" --seed 11 --no-color --request-timeout 30
        --suppress-health-check too_slow,filter_too_much --report junit)

# One schemathesis run (`$1` names it: its output goes to $SDPGD_ARTIFACTS/schemathesis-$1.log, its
# JUnit report under $SDPGD_ARTIFACTS/schemathesis/$1). Fails on a finding (schemathesis' exit
# status) and also on an internal error: schemathesis 4.3.2 reports a crash in one of its worker
# threads (a Python traceback) and still exits 0 with every check passed.
run_schemathesis() {
  local name=$1 log="$SDPGD_ARTIFACTS/schemathesis-$1.log" rc
  shift
  echo "schemathesis: $name"
  set +e
  "$st" --config-file "$SDPGD_REPO/tests/schemathesis/schemathesis.toml" run "$SDPGD_HTTP/openapi.json" "${common[@]}" \
    --report-dir "$SDPGD_ARTIFACTS/schemathesis/$name" "$@" 2>&1 | tee "$log"
  rc=${PIPESTATUS[0]}
  set -e
  if grep -qE 'Traceback \(most recent call last\)|Exception in thread|Internal error' "$log"; then
    echo "FAIL: schemathesis ($name) had an internal error (see above and $log); its verdict does not cover what it skipped"
    return 1
  fi
  [ "$rc" -eq 0 ] || echo "FAIL: schemathesis ($name) exited with $rc"
  return "$rc"
}

run_schemathesis with-token -H "Authorization: Bearer $token"
