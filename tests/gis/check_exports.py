"""Grid exports of a live sdpgd server, read back by GDAL and checked against the job's JSON grid.

usage: check_exports.py BASE_URL RUN_JSON WORKDIR

For the run with a geodetic origin (UTM) and without (local engineering CRS): submit an sdpgd job
with a grid, download grid.tif / grid.asc / grid.xyz, and check with GDAL (gdalinfo -json,
gdal_translate to raw float32, gdaltransform for the geodesy through PROJ):
size, geotransform, CRS, nodata, band descriptions, and every cell's values (elevation = −seabed_z,
uncertainty, count) against the JSON. Exits non-zero at the first failed check.
"""

import json
import math
import os
import struct
import subprocess
import sys
import time
import urllib.error
import urllib.request

base, run_path, work = sys.argv[1], sys.argv[2], sys.argv[3]
NODATA = -99999.0
# Off Bergen, Norway: a Norway-exception position (6° zone 31 by longitude, UTM zone 32V by the
# exception) — EPSG 32632.
ORIGIN = {"latitude": 60.39, "longitude": 5.2}
EPSG = 32632
passed = 0


def check(ok, what):
    global passed
    if not ok:
        print(f"FAIL: {what}")
        sys.exit(1)
    passed += 1
    print(f"ok: {what}")


def request(method, path, body=None):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(base + path, data=data, method=method, headers={"Content-Type": "application/json"} if data else {})
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


def run(*cmd):
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout


def gdalinfo(path):
    return json.loads(run("gdalinfo", "-json", path))


def raw_band(path, band, name):
    """Band `band` of a raster as float32 values, row-major (GDAL's ENVI raw, little-endian)."""
    out = os.path.join(work, name + ".bin")
    run("gdal_translate", "-q", "-of", "ENVI", "-ot", "Float32", "-b", str(band), "-co", "INTERLEAVE=BSQ", path, out)
    with open(out, "rb") as f:
        raw = f.read()
    hdr = open(out[:-4] + ".hdr").read() if os.path.exists(out[:-4] + ".hdr") else open(out + ".hdr").read()
    order = ">" if "byte order = 1" in hdr else "<"
    return list(struct.unpack(f"{order}{len(raw) // 4}f", raw))


def radii(lat0):
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    s = math.sin(math.radians(lat0))
    w = math.sqrt(1 - e2 * s * s)
    return a * (1 - e2) / w**3, a / w  # meridian, prime vertical


def to_local(lonlat, origin):
    """(lon, lat) degrees → (north, east) metres on the origin's tangent plane (first order)."""
    m, nu = radii(origin["latitude"])
    lon, lat = lonlat
    return (math.radians(lat - origin["latitude"]) * m, math.radians(lon - origin["longitude"]) * nu * math.cos(math.radians(origin["latitude"])))


def unproject(points, epsg):
    """UTM (E, N) → (lon, lat) through PROJ (gdaltransform)."""
    text = "\n".join(f"{e:.4f} {n:.4f}" for e, n in points) + "\n"
    out = subprocess.run(["gdaltransform", "-s_srs", f"EPSG:{epsg}", "-t_srs", "+proj=longlat +datum=WGS84 +no_defs", "-output_xy"],
                         input=text, check=True, capture_output=True, text=True).stdout
    return [tuple(float(v) for v in line.split()[:2]) for line in out.strip().splitlines()]


def close(a, b, tol):
    return abs(a - b) <= tol * max(1.0, abs(b))


def upload(run_doc):
    st, _, body = request("POST", "/runs", run_doc)
    check(st == 201, f"run uploaded ({st} {body[:200]!r})")
    return json.loads(body)["id"]


def submit_grid_job(run_doc):
    return run_grid_job("sdpgd", {"inputs": {"run": upload(run_doc)}, "settings": {"posterior": True}, "grid": {"cell_size": 1.0}})


def run_grid_job(process, request_body):
    st, _, body = request("POST", f"/processes/{process}/execution", request_body)
    check(st == 201, f"{process} job submitted ({st} {body[:200]!r})")
    job = json.loads(body)["jobID"]
    deadline = time.time() + 300
    while time.time() < deadline:
        st, _, body = request("GET", f"/jobs/{job}")
        status = json.loads(body)["status"]
        if status in ("successful", "failed", "dismissed"):
            break
        time.sleep(0.5)
    check(status == "successful", f"job {job} successful ({body[:300]!r})")
    st, _, body = request("GET", f"/jobs/{job}/results")
    grid = json.loads(body)["grid"]
    check(isinstance(grid, dict) and grid["nx"] > 1 and grid["ny"] > 1, f"the job made a grid ({grid.get('nx')} × {grid.get('ny')})")
    return job, grid


def expected_rasters(g):
    """elevation, uncertainty, count in map order (row 0 north, column = east), None where empty."""
    nx, ny = g["nx"], g["ny"]
    elev, unc, cnt = [], [], []
    for r in range(nx):
        i = nx - 1 - r
        for c in range(ny):
            k = c * nx + i
            z = g["elevation"][k]
            elev.append(None if z is None else -z)
            unc.append(None if z is None else g["uncertainty"][k])
            cnt.append(None if z is None else float(g["hits"][k]))
    return elev, unc, cnt


def compare_band(got, want, what):
    check(len(got) == len(want), f"{what}: {len(want)} cells")
    worst = 0.0
    for k, (a, b) in enumerate(zip(got, want)):
        if b is None:
            if a != NODATA:
                check(False, f"{what}: empty cell {k} is {a}, not nodata")
            continue
        if not close(a, b, 1e-6):
            check(False, f"{what}: cell {k} is {a}, the JSON grid says {b}")
        worst = max(worst, abs(a - b))
    check(True, f"{what}: every cell matches the JSON grid (max |Δ| {worst:.2e}, float32)")


def local_geotransform(g):
    cell = g["cell_size"]
    return [g["y_min"], cell, 0.0, g["x_min"] + g["nx"] * cell, 0.0, -cell]


def download(path, name):
    st, headers, body = request("GET", path)
    check(st == 200, f"GET {path} → {st} {headers.get('Content-Type')}")
    out = os.path.join(work, name)
    with open(out, "wb") as f:
        f.write(body)
    return out


def check_tif(path, g, label, origin):
    info = gdalinfo(path)
    check(info["driverShortName"] == "GTiff", f"{label} tif: GDAL opens it as GTiff")
    check(info["size"] == [g["ny"], g["nx"]], f"{label} tif: size {info['size']} = [ny, nx] = [{g['ny']}, {g['nx']}]")
    bands = info["bands"]
    check(len(bands) == 3 and all(b["type"] == "Float32" for b in bands), f"{label} tif: three Float32 bands")
    check(all(b.get("noDataValue") == NODATA for b in bands), f"{label} tif: nodata {NODATA} on every band")
    check([b.get("description") for b in bands] == ["elevation", "uncertainty", "count"], f"{label} tif: band descriptions {[b.get('description') for b in bands]}")
    wkt = info["coordinateSystem"]["wkt"]
    gt = info["geoTransform"]
    if origin is None:
        check(("LOCAL_CS" in wkt or "ENGCRS" in wkt or "LOCAL_CS" in wkt.upper()) and "metre" in wkt, f"{label} tif: a local engineering CRS in metres ({wkt[:80]}...)")
        want = local_geotransform(g)
        check(all(abs(a - b) < 1e-9 for a, b in zip(gt, want)), f"{label} tif: geotransform {gt} = {want}")
    else:
        check(f'ID["EPSG",{EPSG}]' in wkt, f"{label} tif: CRS EPSG {EPSG} ({wkt.splitlines()[0] if wkt else ''})")
        # Every corner cell's centre, mapped by the geotransform and brought back to lat/lon by
        # PROJ, lies at its NED position from the origin.
        nx, ny, cell = g["nx"], g["ny"], g["cell_size"]
        cells = [(0, 0), (nx - 1, 0), (0, ny - 1), (nx - 1, ny - 1), (nx // 2, ny // 2)]
        pts = []
        for i, j in cells:
            col, row = j + 0.5, (nx - 1 - i) + 0.5
            pts.append((gt[0] + gt[1] * col + gt[2] * row, gt[3] + gt[4] * col + gt[5] * row))
        worst = 0.0
        for (i, j), ll in zip(cells, unproject(pts, EPSG)):
            north, east = to_local(ll, origin)
            xw, yw = g["x_min"] + (i + 0.5) * cell, g["y_min"] + (j + 0.5) * cell
            worst = max(worst, math.hypot(north - xw, east - yw))
        check(worst < 0.02, f"{label} tif: cell centres through the geotransform and PROJ land at their NED positions (worst {worst * 1000:.1f} mm)")
        check(abs(gt[2]) > 1e-4, f"{label} tif: the geotransform carries the meridian convergence (rotation term {gt[2]:.5f})")
    elev, unc, cnt = expected_rasters(g)
    compare_band(raw_band(path, 1, f"{label}-b1"), elev, f"{label} tif elevation (= -seabed_z)")
    compare_band(raw_band(path, 2, f"{label}-b2"), unc, f"{label} tif uncertainty")
    compare_band(raw_band(path, 3, f"{label}-b3"), cnt, f"{label} tif count")
    filled = sum(v is not None for v in elev)
    check(0 < filled < len(elev), f"{label} tif: {filled} of {len(elev)} cells filled, the rest nodata")


def check_asc(path, g, label):
    info = gdalinfo(path)
    check(info["driverShortName"] == "AAIGrid", f"{label} asc: GDAL opens it as AAIGrid")
    check(info["size"] == [g["ny"], g["nx"]], f"{label} asc: size {info['size']}")
    check(info["bands"][0].get("noDataValue") == NODATA, f"{label} asc: nodata {NODATA}")
    gt, want = info["geoTransform"], local_geotransform(g)
    check(all(abs(a - b) < 1e-9 for a, b in zip(gt, want)), f"{label} asc: geotransform {gt} = {want} (local CRS)")
    elev, _, _ = expected_rasters(g)
    compare_band(raw_band(path, 1, f"{label}-asc"), elev, f"{label} asc elevation")


def check_xyz(path, g, label, origin):
    lines = [l.split() for l in open(path).read().strip().splitlines()]
    elev, _, _ = expected_rasters(g)
    filled = [(k, v) for k, v in enumerate(elev) if v is not None]
    check(len(lines) == len(filled) and all(len(l) == 3 for l in lines), f"{label} xyz: one `x y z` line per filled cell ({len(filled)})")
    nx, ny, cell = g["nx"], g["ny"], g["cell_size"]
    pts = [(float(l[0]), float(l[1])) for l in lines]
    if origin is not None:
        back = unproject(pts, EPSG)
    worst_pos, worst_z = 0.0, 0.0
    for n, ((k, want), line) in enumerate(zip(filled, lines)):
        r, c = divmod(k, ny)
        i, j = nx - 1 - r, c
        xw, yw = g["x_min"] + (i + 0.5) * cell, g["y_min"] + (j + 0.5) * cell
        if origin is None:
            north, east = pts[n][1], pts[n][0]
        else:
            north, east = to_local(back[n], origin)
        worst_pos = max(worst_pos, math.hypot(north - xw, east - yw))
        worst_z = max(worst_z, abs(float(line[2]) - want))
    check(worst_pos < 0.01, f"{label} xyz: every point at its cell centre ({'through PROJ' if origin else 'local'}; worst {worst_pos * 1000:.1f} mm)")
    check(worst_z < 1e-9, f"{label} xyz: elevations = -seabed_z of the JSON grid")


run_doc = json.load(open(run_path))

# A bad origin is refused, naming the field.
bad = dict(run_doc, name="gis bad origin", origin={"latitude": 95.0, "longitude": 0.0})
st, _, body = request("POST", "/runs", bad)
check(st == 400 and json.loads(body).get("field") == "origin.latitude", f"origin latitude 95° refused naming origin.latitude ({st} {body[:200]!r})")

for label, origin in [("utm", ORIGIN), ("local", None)]:
    doc = dict(run_doc, name=f"gis {label}")
    if origin:
        doc["origin"] = origin
    job, grid = submit_grid_job(doc)
    check(grid.get("origin") == origin, f"{label}: the grid records the run's origin ({grid.get('origin')})")
    files = {}
    for ext, ctype in [("tif", "image/tiff"), ("asc", "text/plain"), ("xyz", "text/plain")]:
        st, headers, body = request("GET", f"/jobs/{job}/results/grid.{ext}")
        check(st == 200 and headers.get("Content-Type", "").startswith(ctype), f"{label}: GET grid.{ext} → {st} {headers.get('Content-Type')}")
        files[ext] = os.path.join(work, f"{label}.{ext}")
        with open(files[ext], "wb") as f:
            f.write(body)
    check_tif(files["tif"], grid, label, origin)
    check_asc(files["asc"], grid, label)
    check_xyz(files["xyz"], grid, label, origin)

# A survey grid over two runs (process survey-grid, docs/survey.md): its exports, and a tile's
# GeoTIFF (the way a survey larger than one document is read), each against its JSON.
second = dict(run_doc, name="gis survey second", origin=ORIGIN)
second["ranges"] = dict(run_doc["ranges"], values=[[r + 0.05 if r is not None else None for r in row] for row in run_doc["ranges"]["values"]])
ids = [upload(dict(run_doc, name="gis survey first", origin=ORIGIN)), upload(second)]
job, grid = run_grid_job("survey-grid", {"inputs": {"runs": ids}, "settings": {"posterior": True}, "grid": {"cell_size": 1.0}})
check(grid.get("origin") == ORIGIN and grid.get("soundings") == "all", f"survey: the grid records the runs' origin and sounding set")
check_tif(download(f"/jobs/{job}/results/grid.tif", "survey.tif"), grid, "survey", ORIGIN)
check_asc(download(f"/jobs/{job}/results/grid.asc", "survey.asc"), grid, "survey")
check_xyz(download(f"/jobs/{job}/results/grid.xyz", "survey.xyz"), grid, "survey", ORIGIN)
st, _, body = request("GET", f"/jobs/{job}/results/grid/tiles/0/0?size=16")
tile = json.loads(body)
check(st == 200 and tile["nx"] == min(16, grid["nx"]) and tile["ny"] == min(16, grid["ny"]), f"survey tile (0, 0) of 16 cells: {tile.get('nx')} × {tile.get('ny')}")
check_tif(download(f"/jobs/{job}/results/grid/tiles/0/0?size=16&format=tif", "survey-tile.tif"), tile, "survey tile", ORIGIN)

st, _, _ = request("GET", "/jobs/no-such-job/results/grid.tif")
check(st == 404, "grid.tif of an unknown job: 404")
print(f"gis: all {passed} checks passed")
