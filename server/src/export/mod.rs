//! Grid exports in the formats surveyors load into GIS and hydrographic tools: GeoTIFF
//! ([`geotiff`]), ESRI ASCII grid and XYZ ([`text`]).
//!
//! ## Conventions (all formats)
//! - **Elevation positive up**, metres, relative to the run's NED origin (the water surface when
//!   depths come from a pressure sensor): `elevation = −seabed_z` of the job's JSON grid (NED,
//!   z down). A seabed 12 m below the surface is −12.
//! - **Map axes**: easting = the NED y offset, northing = the NED x offset. The JSON grid's cell
//!   (i, j) (i along x = north, j along y = east) is raster column j, row nx − 1 − i (row 0 is
//!   the northernmost).
//! - **CRS**: with the run's `origin` (latitude, longitude), the UTM zone of the origin on WGS 84
//!   (EPSG 326zz / 327zz); the GeoTIFF is placed by an affine transform, the linearisation of
//!   NED → UTM at the origin (meridian convergence and point scale included; it departs from the
//!   exact projection by about d² / 2R: under 0.1 m within 1 km of the origin), the XYZ has
//!   every cell centre projected exactly. Without an origin: a local engineering CRS in metres,
//!   easting/northing from the origin.
//! - **Nodata** −99999 where no sounding reached a cell (every band, and the count band too).

pub mod geotiff;
pub mod text;
pub mod utm;

use serde_json::Value;

/// The nodata value of every export.
pub const NODATA: f64 = -99_999.0;

/// A grid export format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// `grid.tif`: GeoTIFF, float32 bands elevation, uncertainty, count.
    GeoTiff,
    /// `grid.asc`: ESRI ASCII grid of the elevation.
    Asc,
    /// `grid.xyz`: one filled cell per line, `easting northing elevation`.
    Xyz,
}

impl Format {
    /// By file name (`grid.tif`, `grid.asc`, `grid.xyz`) or bare format name (`tif`, `asc`, `xyz`).
    pub fn parse(name: &str) -> Option<Format> {
        match name.strip_prefix("grid.").unwrap_or(name) {
            "tif" | "tiff" | "geotiff" => Some(Format::GeoTiff),
            "asc" => Some(Format::Asc),
            "xyz" => Some(Format::Xyz),
            _ => None,
        }
    }
    pub fn file_name(&self) -> &'static str {
        match self {
            Format::GeoTiff => "grid.tif",
            Format::Asc => "grid.asc",
            Format::Xyz => "grid.xyz",
        }
    }
    pub fn content_type(&self) -> &'static str {
        match self {
            Format::GeoTiff => "image/tiff; application=geotiff",
            Format::Asc | Format::Xyz => "text/plain; charset=utf-8",
        }
    }
}

/// Where the grid lies on the Earth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Georef {
    /// Local engineering CRS: metres east/north of the NED origin.
    Local,
    /// The origin's UTM zone.
    Utm { origin: (f64, f64), placement: utm::Placement },
}

/// A job's grid as the exports see it (map axes, elevation up).
#[derive(Clone, Debug, PartialEq)]
pub struct MapGrid {
    /// Columns (east cells) and rows (north cells).
    pub width: usize,
    pub height: usize,
    /// Local easting of the west edge and northing of the north edge, m.
    pub west: f64,
    pub north: f64,
    pub cell: f64,
    /// Row-major from the north-west cell; NaN where empty.
    pub elevation: Vec<f64>,
    pub uncertainty: Vec<f64>,
    /// Hits per cell (NaN where empty).
    pub count: Vec<f64>,
    pub georef: Georef,
}

/// Why a grid cannot be exported (the field and the reason).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ExportError {
    pub field: &'static str,
    pub reason: String,
}

fn err(field: &'static str, reason: impl Into<String>) -> ExportError {
    ExportError { field, reason: reason.into() }
}

impl MapGrid {
    /// From a result document's `grid` member (the serialised `estimator::grid::SeabedGrid`
    /// plus `origin` and `frame`, as `exec` stores it).
    pub fn from_json(grid: &Value) -> Result<MapGrid, ExportError> {
        let g = estimator::grid::SeabedGrid::from_json(grid).map_err(|e| err("grid", e.reason))?;
        let (nx, ny, x_min, y_min, cell) = (g.nx, g.ny, g.x_min, g.y_min, g.cell_size);
        let (z, u) = (&g.elevation, &g.uncertainty);
        if grid.get("frame").and_then(Value::as_str).is_some_and(|f| f != "ned") {
            return Err(err("frame", "grid exports are defined for NED runs (x north, y east, z down); this run's frame is not NED"));
        }
        let georef = match grid.get("origin").filter(|o| !o.is_null()) {
            None => Georef::Local,
            Some(o) => {
                let lat = o.get("latitude").and_then(Value::as_f64).ok_or_else(|| err("origin.latitude", "missing"))?;
                let lon = o.get("longitude").and_then(Value::as_f64).ok_or_else(|| err("origin.longitude", "missing"))?;
                let placement = utm::Placement::at(lat, lon)
                    .ok_or_else(|| err("origin.latitude", format!("{lat}° is outside the UTM latitudes (80° S to 84° N); remove the origin for a local CRS")))?;
                Georef::Utm { origin: (lat, lon), placement }
            }
        };
        // Map raster: column c = j (east), row r = nx − 1 − i (north down).
        let (width, height) = (ny, nx);
        let mut m = MapGrid {
            width,
            height,
            west: y_min,
            north: x_min + nx as f64 * cell,
            cell,
            elevation: Vec::with_capacity(nx * ny),
            uncertainty: Vec::with_capacity(nx * ny),
            count: Vec::with_capacity(nx * ny),
            georef,
        };
        for r in 0..height {
            let i = nx - 1 - r;
            for c in 0..width {
                let k = c * nx + i;
                let filled = z[k].is_finite();
                m.elevation.push(if filled { -z[k] } else { f64::NAN });
                m.uncertainty.push(if filled { u[k] } else { f64::NAN });
                m.count.push(if filled { g.hits[k] as f64 } else { f64::NAN });
            }
        }
        Ok(m)
    }

    /// Local (east, north) of a raster position (column, row; integers are cell corners).
    pub fn local(&self, col: f64, row: f64) -> (f64, f64) {
        (self.west + col * self.cell, self.north - row * self.cell)
    }

    /// Map coordinates (CRS units) of a local point: exact projection for UTM.
    pub fn map_exact(&self, east: f64, north: f64) -> (f64, f64) {
        match self.georef {
            Georef::Local => (east, north),
            Georef::Utm { origin, placement } => {
                let (lat, lon) = utm::offset(origin.0, origin.1, north, east);
                placement.zone.forward(lat, lon)
            }
        }
    }

    /// The affine raster → map transform `[x0, dx/dcol, dx/drow, y0, dy/dcol, dy/drow]`
    /// (GDAL's geotransform order), of the raster's corner (0, 0).
    pub fn geotransform(&self) -> [f64; 6] {
        let (e0, n0) = self.local(0.0, 0.0);
        match self.georef {
            Georef::Local => [e0, self.cell, 0.0, n0, 0.0, -self.cell],
            Georef::Utm { placement, .. } => {
                let j = placement.jacobian;
                let (x0, y0) = placement.linear(e0, n0);
                [x0, j[0][0] * self.cell, -j[0][1] * self.cell, y0, j[1][0] * self.cell, -j[1][1] * self.cell]
            }
        }
    }

    /// A one-line description of the CRS.
    pub fn crs_name(&self) -> String {
        match self.georef {
            Georef::Local => "sdpgd local NED origin: easting = NED y, northing = NED x, metres".to_string(),
            Georef::Utm { placement, .. } => placement.zone.name(),
        }
    }
}

/// The bytes of a grid export (of a result document's `grid` member).
pub fn export(grid: &Value, format: Format) -> Result<Vec<u8>, ExportError> {
    let m = MapGrid::from_json(grid)?;
    Ok(match format {
        Format::GeoTiff => geotiff::write(&m).map_err(|e| err("grid", format!("GeoTIFF encoder: {e}")))?,
        Format::Asc => text::asc(&m).into_bytes(),
        Format::Xyz => text::xyz(&m).into_bytes(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// nx = 3 (north), ny = 2 (east); z = 10 + i + 10 j; cell (2, 1) empty.
    pub(crate) fn sample(origin: Value) -> Value {
        let (nx, ny) = (3usize, 2usize);
        let mut z = vec![];
        let mut u = vec![];
        let mut h = vec![];
        for j in 0..ny {
            for i in 0..nx {
                let empty = i == 2 && j == 1;
                z.push(if empty { Value::Null } else { json!(10.0 + i as f64 + 10.0 * j as f64) });
                u.push(if empty { Value::Null } else { json!(0.1 * (i + 1) as f64) });
                h.push(json!(if empty { 0 } else { i + j + 1 }));
            }
        }
        json!({"nx": nx, "ny": ny, "x_min": 100.0, "y_min": -20.0, "cell_size": 2.0, "elevation": z, "uncertainty": u, "hits": h, "origin": origin, "frame": "ned"})
    }

    #[test]
    fn map_axes_flip_rows_and_negate_depth() {
        let m = MapGrid::from_json(&sample(Value::Null)).unwrap();
        assert_eq!((m.width, m.height), (2, 3));
        assert_eq!((m.west, m.north), (-20.0, 106.0));
        // row 0 = i 2 (north): (i2, j0) = 12 → −12; (i2, j1) empty.
        assert_eq!(m.elevation[0], -12.0);
        assert!(m.elevation[1].is_nan() && m.count[1].is_nan());
        // row 2 = i 0: (i0, j1) = 20 → −20, count 2.
        assert_eq!((m.elevation[5], m.count[5], m.uncertainty[5]), (-20.0, 2.0, 0.1));
        assert_eq!(m.geotransform(), [-20.0, 2.0, 0.0, 106.0, 0.0, -2.0]);
    }

    #[test]
    fn utm_geotransform_is_the_linearised_projection() {
        let m = MapGrid::from_json(&sample(json!({"latitude": 50.0, "longitude": 8.5}))).unwrap();
        let gt = m.geotransform();
        // Each raster corner by the affine vs the exact projection: within millimetres here.
        for (c, r) in [(0.0, 0.0), (2.0, 0.0), (0.0, 3.0), (2.0, 3.0)] {
            let (e, n) = m.local(c, r);
            let exact = m.map_exact(e, n);
            let affine = (gt[0] + gt[1] * c + gt[2] * r, gt[3] + gt[4] * c + gt[5] * r);
            assert!((exact.0 - affine.0).abs() < 5e-3 && (exact.1 - affine.1).abs() < 5e-3, "{exact:?} {affine:?}");
        }
        assert_eq!(m.crs_name(), "WGS 84 / UTM zone 32N");
    }

    #[test]
    fn bad_grids_are_named() {
        let mut g = sample(json!({"latitude": 86.0, "longitude": 0.0}));
        assert_eq!(MapGrid::from_json(&g).unwrap_err().field, "origin.latitude");
        g["origin"] = Value::Null;
        g["frame"] = json!("enu");
        assert_eq!(MapGrid::from_json(&g).unwrap_err().field, "frame");
        g["frame"] = json!("ned");
        g["nx"] = json!(4);
        assert_eq!(MapGrid::from_json(&g).unwrap_err().field, "grid");
        assert_eq!(Format::parse("grid.tif"), Some(Format::GeoTiff));
        assert_eq!(Format::parse("grid.png"), None);
    }
}
