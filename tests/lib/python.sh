# Shared helper for system suites: one Python virtual environment for all suites, in the target
# directory (so a fresh clone and CI create it themselves), with the packages a suite asks for.
#
#   source "$SDPGD_REPO/tests/lib/python.sh"
#   python_env OWSLib==0.35.0 schemathesis==4.3.2 || { echo "SKIP: ..."; exit 0; }
#   "$SDPGD_PY" -m pytest ...
#
# Returns 1 (after saying why) when Python or the packages cannot be had on this machine.
python_env() {
  local venv="${SDPGD_ARTIFACTS%/}/../pyvenv"
  if ! command -v python3 >/dev/null 2>&1; then echo "python3 not found" >&2; return 1; fi
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv" >&2 || { echo "python3 -m venv failed" >&2; return 1; }
    "$venv/bin/python" -m pip install -q --upgrade pip >&2 || true
  fi
  if [ "$#" -gt 0 ]; then
    "$venv/bin/python" -m pip install -q "$@" >&2 || { echo "pip install $* failed" >&2; return 1; }
  fi
  SDPGD_PY="$venv/bin/python"
  export SDPGD_PY
}
