//! The text exports: ESRI ASCII grid (`.asc`) and XYZ (`.xyz`).
//!
//! - `.asc`: the Esri ASCII raster format (header `ncols`, `nrows`, `xllcorner`, `yllcorner`,
//!   `cellsize`, `NODATA_value`, then `nrows` lines of `ncols` elevations, north row first).
//!   Always in the **local** CRS (easting/northing metres from the NED origin): the format has no
//!   rotation terms, so it cannot hold the UTM placement's meridian convergence; for UTM use the
//!   GeoTIFF or the XYZ.
//! - `.xyz`: one line per filled cell, `easting northing elevation` (space separated, cell
//!   centres, north row first, west to east, like GMT's `grd2xyz` without nodata), in the
//!   GeoTIFF's CRS: every cell centre projected exactly to UTM when the run has an origin.

use std::fmt::Write;

use super::{MapGrid, NODATA};

fn value(v: f64) -> String {
    if v.is_finite() { format!("{v}") } else { format!("{NODATA}") }
}

/// The elevation as an ESRI ASCII grid (local CRS).
pub fn asc(m: &MapGrid) -> String {
    let mut s = String::new();
    let (west, south) = m.local(0.0, m.height as f64);
    let _ = write!(
        s,
        "ncols {}\nnrows {}\nxllcorner {west}\nyllcorner {south}\ncellsize {}\nNODATA_value {NODATA}\n",
        m.width, m.height, m.cell
    );
    for row in m.elevation.chunks(m.width) {
        let line: Vec<String> = row.iter().map(|v| value(*v)).collect();
        s.push_str(&line.join(" "));
        s.push('\n');
    }
    s
}

/// The filled cells as `easting northing elevation` lines (the GeoTIFF's CRS, exact projection).
pub fn xyz(m: &MapGrid) -> String {
    let mut s = String::new();
    for r in 0..m.height {
        for c in 0..m.width {
            let z = m.elevation[r * m.width + c];
            if !z.is_finite() {
                continue;
            }
            let (e, n) = m.local(c as f64 + 0.5, r as f64 + 0.5);
            let (x, y) = m.map_exact(e, n);
            let _ = writeln!(s, "{x:.3} {y:.3} {z}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::super::tests::sample;
    use super::*;
    use serde_json::{Value, json};

    #[test]
    fn asc_header_rows_and_nodata() {
        let m = MapGrid::from_json(&sample(Value::Null)).unwrap();
        let a = asc(&m);
        let lines: Vec<&str> = a.lines().collect();
        assert_eq!(&lines[..6], &["ncols 2", "nrows 3", "xllcorner -20", "yllcorner 100", "cellsize 2", "NODATA_value -99999"]);
        assert_eq!(&lines[6..], &["-12 -99999", "-11 -21", "-10 -20"]);
    }

    #[test]
    fn xyz_has_filled_cell_centres() {
        let m = MapGrid::from_json(&sample(Value::Null)).unwrap();
        let x = xyz(&m);
        let lines: Vec<&str> = x.lines().collect();
        assert_eq!(lines.len(), 5);
        // north-west cell: east −20 + 1, north 106 − 1, elevation −12
        assert_eq!(lines[0], "-19.000 105.000 -12");
        assert_eq!(lines[4], "-17.000 101.000 -20");
        // With an origin the centres are projected: the NW centre is 19 m west, 105 m north of 50°N 8.5°E.
        let m = MapGrid::from_json(&sample(json!({"latitude": 50.0, "longitude": 8.5}))).unwrap();
        let first: Vec<f64> = xyz(&m).lines().next().unwrap().split(' ').map(|v| v.parse().unwrap()).collect();
        // (the linearised placement agrees to millimetres this close; the convergence, −0.38°,
        // moves the point 0.7 m east of a plain translation)
        let (e, n) = crate::export::utm::Placement::at(50.0, 8.5).unwrap().linear(-19.0, 105.0);
        assert!((first[0] - e).abs() < 0.01 && (first[1] - n).abs() < 0.01, "{first:?} {e} {n}");
        assert!((e - (464_166.5408 - 19.0 * 0.9996)).abs() > 0.5);
    }
}
