#!/usr/bin/env bash
# Grid exports read back by GDAL (`gdalinfo -json`, `gdal_translate`, `gdaltransform` from
# Debian's gdal-bin, installed here with apt-get when missing): a simulated lawnmower run is
# gridded by a live server twice, once with a geodetic origin (UTM) and once without (local
# CRS), and every export (grid.tif, grid.asc, grid.xyz) is checked against the job's JSON grid
# for size, geotransform, CRS, nodata and values (tests/gis/check_exports.py, Python stdlib
# only). Prints `SKIP: …` and exits 0 where GDAL cannot be had.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
source "$SDPGD_REPO/tests/lib/server.sh"

if ! command -v gdalinfo >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "gis: installing gdal-bin with apt-get" >&2
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends gdal-bin) >"$SDPGD_ARTIFACTS/gis-apt.log" 2>&1 || true
  fi
fi
command -v gdalinfo >/dev/null 2>&1 || { echo "SKIP: gis: GDAL (gdal-bin) cannot be had here"; exit 0; }
command -v python3 >/dev/null 2>&1 || { echo "SKIP: gis: python3 not found"; exit 0; }
gdalinfo --version

work=$(mktemp -d "${TMPDIR:-/tmp}/sdpgd-gis-XXXXXX")
trap 'stop_server; rm -rf "$work"' EXIT
# A short lawnmower survey (two legs), noisy ranges.
"$SDPGD_CLIENT_BIN" simulate --mission lawnmower --distortion 4 --noise 0.1 --seed 5 --duration 60 -o "$work/run.json" >/dev/null

start_server
python3 "$here/check_exports.py" "$SDPGD_HTTP" "$work/run.json" "$work"
