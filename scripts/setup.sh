#!/usr/bin/env bash
# Install the one system package sdpgd needs: OpenBLAS (the SDP solver's BLAS/LAPACK).
# Idempotent; does nothing when the library is already there.
set -euo pipefail

have_openblas() {
  # The linker needs the unversioned libopenblas.so from the -dev package. The ld cache can
  # still list it after the package was removed, so the file itself (through any alternatives
  # link) must exist.
  local p
  for p in $(ldconfig -p 2>/dev/null | awk '/libopenblas\.so /{print $NF}') \
           /usr/lib/x86_64-linux-gnu/libopenblas.so /usr/lib/aarch64-linux-gnu/libopenblas.so; do
    [ -e "$p" ] && return 0
  done
  return 1
}

if have_openblas; then
  exit 0
fi

echo "sdpgd: OpenBLAS development files are missing; installing libopenblas-dev ..." >&2
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
      echo "sdpgd: run as root or install sudo, or run: apt-get install -y libopenblas-dev" >&2; exit 1
    fi
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq libopenblas-dev >/dev/null
  have_openblas && { echo "sdpgd: libopenblas-dev installed." >&2; exit 0; }
fi
cat >&2 <<'MSG'
sdpgd: could not install OpenBLAS automatically. Install it with your package manager:
  Debian/Ubuntu: apt-get install libopenblas-dev
  Fedora:        dnf install openblas-devel
  macOS:         brew install openblas   (and set RUSTFLAGS=-L$(brew --prefix openblas)/lib)
MSG
exit 1
