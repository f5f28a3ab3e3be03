//! Gridding of reconstructed seabed soundings into a regular elevation grid.
//!
//! Each sounding (x, y, elevation z, standard deviation σ) contributes to every cell whose
//! centre lies within `search_radius` of it, with the Gaussian weight
//! w = exp(−r² / (2 s²)), s = `gaussian_width` — the Gaussian-weighted mean that MB-System's
//! `mbgrid` uses by default (`-F1`). For cell c:
//!
//! ```text
//! ẑ_c   = Σ w_i z_i / Σ w_i
//! σ̂_c²  = Σ w_i² σ_i² / (Σ w_i)²          (propagated posterior uncertainty of the weighted mean)
//! hits_c = #{ i : r_i ≤ footprint }       (soundings within half a cell diagonal of the centre)
//! ```
//!
//! Cells that no sounding reaches are empty (NaN elevation and uncertainty, zero hits); nothing
//! is interpolated into them.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// One reconstructed sounding.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sounding {
    pub x: f64,
    pub y: f64,
    /// Seabed elevation (vehicle depth minus range, or the reconstruction's equivalent).
    pub z: f64,
    /// Standard deviation of `z` (posterior); 0 when unknown.
    pub sigma: f64,
}

/// Where and how finely to grid.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Cell size in metres.
    pub cell_size: f64,
    /// `[x_min, x_max, y_min, y_max]`; the soundings' bounding box (padded by one cell) when absent.
    #[serde(default)]
    pub extent: Option<[f64; 4]>,
    /// Gaussian width s in metres (default: one cell).
    #[serde(default)]
    pub gaussian_width: Option<f64>,
    /// Search radius in metres (default: 3 s).
    #[serde(default)]
    pub search_radius: Option<f64>,
}

/// Largest grid accepted, in cells.
pub const MAX_CELLS: usize = 4_000_000;

/// A bad grid request, naming the field.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("grid.{field}: {reason}")]
pub struct GridError {
    pub field: &'static str,
    pub reason: String,
}

/// A regular grid, row-major from (x_min, y_min): cell (i, j) has centre
/// (x_min + (i + ½)·cell, y_min + (j + ½)·cell) and index j·nx + i.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeabedGrid {
    pub nx: usize,
    pub ny: usize,
    pub x_min: f64,
    pub y_min: f64,
    pub cell_size: f64,
    /// ẑ per cell (NaN: empty).
    pub elevation: Vec<f64>,
    /// σ̂ per cell (NaN: empty).
    pub uncertainty: Vec<f64>,
    /// Soundings within the cell's footprint.
    pub hits: Vec<u32>,
}

impl SeabedGrid {
    /// Number of cells with an elevation.
    pub fn filled(&self) -> usize {
        self.elevation.iter().filter(|v| v.is_finite()).count()
    }
}

/// Grid `soundings` (non-finite ones are skipped) as the module doc says.
pub fn grid(soundings: &[Sounding], spec: &GridSpec) -> Result<SeabedGrid, GridError> {
    let cell = spec.cell_size;
    if !(cell.is_finite() && cell > 0.0) {
        return Err(GridError { field: "cell_size", reason: "must be a positive number of metres".into() });
    }
    let s = spec.gaussian_width.unwrap_or(cell);
    if !(s.is_finite() && s > 0.0) {
        return Err(GridError { field: "gaussian_width", reason: "must be a positive number of metres".into() });
    }
    let radius = spec.search_radius.unwrap_or(3.0 * s);
    if !(radius.is_finite() && radius > 0.0) {
        return Err(GridError { field: "search_radius", reason: "must be a positive number of metres".into() });
    }
    let valid: Vec<&Sounding> = soundings
        .iter()
        .filter(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite() && p.sigma.is_finite() && p.sigma >= 0.0)
        .collect();
    let [x_min, x_max, y_min, y_max] = match spec.extent {
        Some(e) => {
            if e.iter().any(|v| !v.is_finite()) || !(e[1] > e[0]) || !(e[3] > e[2]) {
                return Err(GridError { field: "extent", reason: "must be [x_min, x_max, y_min, y_max] with x_max > x_min and y_max > y_min".into() });
            }
            e
        }
        None => {
            if valid.is_empty() {
                return Err(GridError { field: "extent", reason: "no finite soundings to take the extent from".into() });
            }
            let (mut a, mut b, mut c, mut d) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
            for p in &valid {
                a = a.min(p.x);
                b = b.max(p.x);
                c = c.min(p.y);
                d = d.max(p.y);
            }
            [a - cell, b + cell, c - cell, d + cell]
        }
    };
    let nx = ((x_max - x_min) / cell).ceil().max(1.0) as usize;
    let ny = ((y_max - y_min) / cell).ceil().max(1.0) as usize;
    if nx.saturating_mul(ny) > MAX_CELLS {
        return Err(GridError {
            field: "cell_size",
            reason: format!("{nx}x{ny} cells exceed the limit of {MAX_CELLS}; use a larger cell size or a smaller extent"),
        });
    }
    let n = nx * ny;
    let mut sw = vec![0.0; n];
    let mut swz = vec![0.0; n];
    let mut sw2v = vec![0.0; n];
    let mut hits = vec![0u32; n];
    let footprint = 0.5 * cell * std::f64::consts::SQRT_2;
    let reach = (radius / cell).ceil() as isize;
    for p in &valid {
        let ci = ((p.x - x_min) / cell).floor() as isize;
        let cj = ((p.y - y_min) / cell).floor() as isize;
        for j in (cj - reach).max(0)..=(cj + reach).min(ny as isize - 1) {
            for i in (ci - reach).max(0)..=(ci + reach).min(nx as isize - 1) {
                let xc = x_min + (i as f64 + 0.5) * cell;
                let yc = y_min + (j as f64 + 0.5) * cell;
                let r2 = (p.x - xc).powi(2) + (p.y - yc).powi(2);
                if r2 > radius * radius {
                    continue;
                }
                let w = (-r2 / (2.0 * s * s)).exp();
                let c = j as usize * nx + i as usize;
                sw[c] += w;
                swz[c] += w * p.z;
                sw2v[c] += w * w * p.sigma * p.sigma;
                if r2.sqrt() <= footprint {
                    hits[c] += 1;
                }
            }
        }
    }
    let elevation = (0..n).map(|c| if sw[c] > 0.0 { swz[c] / sw[c] } else { f64::NAN }).collect();
    let uncertainty = (0..n).map(|c| if sw[c] > 0.0 { sw2v[c].sqrt() / sw[c] } else { f64::NAN }).collect();
    Ok(SeabedGrid { nx, ny, x_min, y_min, cell_size: cell, elevation, uncertainty, hits })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(cell: f64) -> GridSpec {
        GridSpec { cell_size: cell, extent: Some([0.0, 10.0, 0.0, 4.0]), gaussian_width: None, search_radius: None }
    }

    #[test]
    fn plane_is_reproduced_and_uncertainty_shrinks_with_more_soundings() {
        // A flat seabed at z = 5 sampled densely: every reached cell is exactly 5.
        let mut pts = Vec::new();
        for a in 0..100 {
            for b in 0..40 {
                pts.push(Sounding { x: a as f64 * 0.1, y: b as f64 * 0.1, z: 5.0, sigma: 0.2 });
            }
        }
        let g = grid(&pts, &spec(1.0)).unwrap();
        assert_eq!((g.nx, g.ny), (10, 4));
        assert_eq!(g.filled(), 40);
        for (z, u) in g.elevation.iter().zip(&g.uncertainty) {
            assert!((z - 5.0).abs() < 1e-12);
            assert!(*u < 0.2 && *u > 0.0, "weighted mean of many soundings is surer than one: {u}");
        }
        assert!(g.hits.iter().all(|&h| h > 0));
    }

    #[test]
    fn linear_slope_weighted_mean_is_exact_at_symmetric_cells() {
        // z = 2x on a symmetric sampling around each cell centre → the Gaussian mean is exact.
        let mut pts = Vec::new();
        for a in 0..200 {
            for b in 0..80 {
                let (x, y) = (0.025 + a as f64 * 0.05, 0.025 + b as f64 * 0.05);
                pts.push(Sounding { x, y, z: 2.0 * x, sigma: 0.0 });
            }
        }
        let sp = GridSpec { cell_size: 1.0, extent: Some([0.0, 10.0, 0.0, 4.0]), gaussian_width: Some(0.3), search_radius: Some(0.9) };
        let g = grid(&pts, &sp).unwrap();
        // interior cells (away from the sampled area's edge)
        for j in 1..3 {
            for i in 1..9 {
                let z = g.elevation[j * g.nx + i];
                assert!((z - 2.0 * (i as f64 + 0.5)).abs() < 1e-9, "cell ({i},{j}) = {z}");
                assert_eq!(g.uncertainty[j * g.nx + i], 0.0);
            }
        }
    }

    #[test]
    fn empty_cells_stay_empty_and_bad_specs_are_named() {
        let pts = [Sounding { x: 0.5, y: 0.5, z: 1.0, sigma: 0.1 }];
        let g = grid(&pts, &GridSpec { search_radius: Some(0.8), ..spec(1.0) }).unwrap();
        assert!(g.elevation[0].is_finite());
        assert!(g.elevation[g.nx * g.ny - 1].is_nan());
        assert_eq!(g.hits[g.nx * g.ny - 1], 0);
        assert_eq!(grid(&pts, &spec(0.0)).unwrap_err().field, "cell_size");
        assert_eq!(grid(&pts, &GridSpec { extent: Some([1.0, 0.0, 0.0, 1.0]), ..spec(1.0) }).unwrap_err().field, "extent");
        assert_eq!(grid(&pts, &spec(1e-4)).unwrap_err().field, "cell_size");
        assert_eq!(grid(&[], &GridSpec { extent: None, ..spec(1.0) }).unwrap_err().field, "extent");
    }
}
