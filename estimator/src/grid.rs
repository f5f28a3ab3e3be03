//! Gridding of reconstructed seabed soundings into a regular elevation grid.
//!
//! Each sounding i (x, y, elevation z, standard deviation σ) contributes to every cell whose
//! centre lies within `search_radius` of it, with the Gaussian weight
//! w = exp(−r² / (2 s²)), s = `gaussian_width` — the Gaussian-weighted mean that MB-System's
//! `mbgrid` uses by default (`-F1`). For cell c, sums over the soundings that reach it:
//!
//! ```text
//! ẑ_c     = Σ w_i z_i / Σ w_i                                elevation
//! σ_m,c²  = Σ w_i² σ_i² / (Σ w_i)²                           std² of the weighted mean (noise propagated)
//! n_eff   = (Σ w_i)² / Σ w_i²                                effective number of soundings
//! s_c²    = n_eff / (n_eff − 1) · Σ w_i (z_i − ẑ_c)² / Σ w_i   `spread`: the soundings' weighted std (mbgrid's)
//! σ̄_c²    = Σ w_i σ_i² / Σ w_i                               the noise's share of s_c²
//! τ_c²    = max(0, s_c² − σ̄_c² (1 + 2 √(2 / (n_eff − 1))))   the seabed's own variance under the kernel
//! u_c     = √(σ_m,c² + τ_c²)                                 `uncertainty`
//! hits_c  = #{ i : sounding i lies inside cell c }           `hits`
//! ```
//!
//! **What `uncertainty` is.** The standard deviation of ẑ_c as the seabed elevation at the cell
//! centre: the noise left in the weighted mean (σ_m, which shrinks like 1/√n_eff with more
//! soundings) plus the seabed's variation under the kernel (τ), which the mean of soundings
//! around the centre, not on it, cannot remove whatever their number. It is *not* the
//! standard-deviation layer of MB-System or GMT (`mbgrid -M`, `blockmean -E`): that layer is the
//! spread of the soundings, here `spread` (s_c, weighted like mbgrid's), which contains the noise
//! σ itself and does not shrink with more soundings; nor is it σ_m alone, right only for a
//! seabed flat across the kernel and otherwise far too small (the tests, and `sdpgd survey`
//! against a simulated survey's true seabed, measure how often |ẑ_c − z_true| ≤ u_c and 2 u_c).
//!
//! τ counts only the spread that noise alone does not explain: beyond σ̄_c² *plus two standard
//! errors* of s_c² under Gaussian noise alone (σ̄_c² √(2/(n_eff − 1))). With σ̄_c² only, a flat
//! seabed's chance spread is positive in half the cells, and with n_eff ≈ 100 that chance alone
//! is several times σ_m,c² (84 % of cells within 1 u instead of 68 % in the flat-seabed test).
//! With fewer than two effective soundings (n_eff ≤ 1) the spread is unknown: `spread` NaN, τ 0.
//!
//! Measured alternatives (`sdpgd survey`, docs/survey.md): the spread of the soundings inside
//! the cell only (GMT `blockmean -E`), plus the kernel mean's departure from the cell's own mean,
//! covered 54 % / 82 % of cells within 1 u / 2 u (too small: it misses the relief the kernel's
//! three-cell reach averages in); the kernel spread here covers about 80 % / 98 %, a little
//! conservative, since a mean of soundings spread around the centre averages part of the relief
//! out. Not included: horizontal position error × seabed slope (a full TPU).
//!
//! **Which cells are filled.** A cell has an elevation only when at least one sounding lies
//! inside it (`hits_c ≥ 1`): the search radius spreads a sounding's *weight* over the
//! neighbouring cells' means, never a value into a cell no sounding reached (MB-System's
//! default without `-C` interpolation). `reached` counts the cells within the search radius of
//! some sounding, the coverage the radius alone would claim. Empty cells have NaN elevation,
//! uncertainty and spread and zero hits; nothing is interpolated into them.
//!
//! **Many runs, one grid.** Every sum above is kept per cell in a [`CellSums`] that merges
//! (the weighted mean and Σ w (z − ẑ)² by West's incremental update and Chan et al.'s pairwise
//! combination), so [`GridSums`] — sparse sums on a [`Lattice`] anchored at the extent's corner
//! or at (0, 0) — of several runs merged equal the sums of all their soundings gridded at once,
//! and adding a run to a survey merges its sums without regridding the others.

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
///
/// As JSON (a job's `results.grid`) every NaN is `null`; [`SeabedGrid::from_json`] reads it back.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeabedGrid {
    pub nx: usize,
    pub ny: usize,
    pub x_min: f64,
    pub y_min: f64,
    pub cell_size: f64,
    /// ẑ per cell (NaN: empty).
    #[serde(deserialize_with = "nullable_floats")]
    pub elevation: Vec<f64>,
    /// u_c per cell, the std of ẑ_c as the seabed at the cell centre (NaN: empty); see the module doc.
    #[serde(deserialize_with = "nullable_floats")]
    pub uncertainty: Vec<f64>,
    /// s_c per cell, the std of the soundings inside the cell (GMT `blockmean -E`'s std layer;
    /// NaN: fewer than two inside). Absent from grids made before it existed.
    #[serde(default, deserialize_with = "nullable_floats")]
    pub spread: Vec<f64>,
    /// Soundings inside the cell.
    pub hits: Vec<u32>,
    /// Cells within the search radius of some sounding (filled or not).
    #[serde(default)]
    pub reached: usize,
}

/// A JSON array of numbers and nulls (NaN) as floats.
fn nullable_floats<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

impl SeabedGrid {
    /// Number of cells with an elevation.
    pub fn filled(&self) -> usize {
        self.elevation.iter().filter(|v| v.is_finite()).count()
    }

    /// The centre of cell (i, j).
    pub fn centre(&self, i: usize, j: usize) -> (f64, f64) {
        (self.x_min + (i as f64 + 0.5) * self.cell_size, self.y_min + (j as f64 + 0.5) * self.cell_size)
    }

    /// A grid from its JSON (a job's `results.grid`, nulls for empty cells; other members such
    /// as `frame` and `origin` ignored): the one reader of the service's grids. Errors name the
    /// member; every layer must have nx · ny cells (`spread` may be absent).
    pub fn from_json(v: &serde_json::Value) -> Result<SeabedGrid, GridError> {
        let g: SeabedGrid = serde_path_to_error::deserialize(v).map_err(|e| {
            let path = e.path().to_string();
            GridError { field: "grid", reason: format!("{}{}", if path == "." { String::new() } else { format!("`{path}`: ") }, e.into_inner()) }
        })?;
        let n = g.nx.checked_mul(g.ny).filter(|n| *n > 0).ok_or_else(|| GridError { field: "grid", reason: format!("{} × {} cells", g.nx, g.ny) })?;
        let lens = [g.elevation.len(), g.uncertainty.len(), g.hits.len()];
        if lens.iter().any(|l| *l != n) || !(g.spread.is_empty() || g.spread.len() == n) {
            return Err(GridError {
                field: "grid",
                reason: format!("{} × {} cells with {} elevations, {} uncertainties, {} hits, {} spreads", g.nx, g.ny, lens[0], lens[1], lens[2], g.spread.len()),
            });
        }
        if !(g.cell_size.is_finite() && g.cell_size > 0.0 && g.x_min.is_finite() && g.y_min.is_finite()) {
            return Err(GridError { field: "grid", reason: "cell_size, x_min and y_min must be finite and cell_size positive".into() });
        }
        Ok(g)
    }
}

/// Per-cell sums over the soundings that reach the cell (weights w), mergeable: the weighted
/// mean and Σ w (z − ẑ)² are kept by West's weighted incremental update (one pass, no
/// cancellation in Σwz² − ẑΣwz), and two cells' sums combine by Chan, Golub and LeVeque's
/// pairwise rule ([`CellSums::merge`]), so the sums of two sets of soundings merged equal the
/// sums of the union (to rounding) — what a survey grid keeps per run.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CellSums {
    /// Σ w, Σ w², the weighted mean Σ w z / Σ w, Σ w² σ², Σ w σ².
    pub w: f64,
    pub w2: f64,
    pub mean: f64,
    pub w2v: f64,
    pub wv: f64,
    /// Σ w (z − mean)².
    pub m2: f64,
    /// Soundings inside the cell.
    pub hits: u32,
}

impl CellSums {
    /// Add one sounding of elevation `z` and variance `v` with weight `w` (West 1979).
    fn add(&mut self, w: f64, z: f64, v: f64) {
        self.w += w;
        self.w2 += w * w;
        self.w2v += w * w * v;
        self.wv += w * v;
        let d = z - self.mean;
        self.mean += d * w / self.w;
        self.m2 += w * d * (z - self.mean);
    }

    /// Combine with another set's sums of the same cell (Chan, Golub & LeVeque 1979): the sums
    /// of the union of the two sets of soundings.
    pub fn merge(&mut self, o: &CellSums) {
        self.hits += o.hits;
        if !(o.w > 0.0) {
            return;
        }
        let w = self.w + o.w;
        let d = o.mean - self.mean;
        self.m2 += o.m2 + d * d * self.w * o.w / w;
        self.mean += d * o.w / w;
        self.w = w;
        self.w2 += o.w2;
        self.w2v += o.w2v;
        self.wv += o.wv;
    }
}

/// The grid's geometry and kernel, from a checked spec.
struct Layout {
    nx: usize,
    ny: usize,
    x_min: f64,
    y_min: f64,
    cell: f64,
    s: f64,
    radius: f64,
}

impl Layout {
    /// The cell a point lies in, if inside the grid.
    fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let (i, j) = (((x - self.x_min) / self.cell).floor(), ((y - self.y_min) / self.cell).floor());
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.nx && (j as usize) < self.ny).then(|| j as usize * self.nx + i as usize)
    }

    /// Every cell whose centre lies within the search radius of `p`, with its weight.
    fn reach(&self, p: &Sounding, mut f: impl FnMut(usize, f64)) {
        let reach = (self.radius / self.cell).ceil() as isize;
        let ci = ((p.x - self.x_min) / self.cell).floor() as isize;
        let cj = ((p.y - self.y_min) / self.cell).floor() as isize;
        for j in (cj - reach).max(0)..=(cj + reach).min(self.ny as isize - 1) {
            for i in (ci - reach).max(0)..=(ci + reach).min(self.nx as isize - 1) {
                let xc = self.x_min + (i as f64 + 0.5) * self.cell;
                let yc = self.y_min + (j as f64 + 0.5) * self.cell;
                let r2 = (p.x - xc).powi(2) + (p.y - yc).powi(2);
                if r2 <= self.radius * self.radius {
                    f(j as usize * self.nx + i as usize, (-r2 / (2.0 * self.s * self.s)).exp());
                }
            }
        }
    }
}

/// The soundings that can be gridded (finite position, elevation and σ ≥ 0).
fn valid(soundings: &[Sounding]) -> impl Iterator<Item = &Sounding> {
    soundings.iter().filter(|p| p.x.is_finite() && p.y.is_finite() && p.z.is_finite() && p.sigma.is_finite() && p.sigma >= 0.0)
}

/// Grid `soundings` (non-finite ones are skipped) as the module doc says.
pub fn grid(soundings: &[Sounding], spec: &GridSpec) -> Result<SeabedGrid, GridError> {
    let valid: Vec<&Sounding> = valid(soundings).collect();
    let l = layout(&valid, spec)?;
    let n = l.nx * l.ny;
    let mut sums = vec![CellSums::default(); n];
    for p in &valid {
        if let Some(c) = l.cell_of(p.x, p.y) {
            sums[c].hits += 1;
        }
        let v = p.sigma * p.sigma;
        l.reach(p, |c, w| sums[c].add(w, p.z, v));
    }
    Ok(grid_of_sums(l.nx, l.ny, l.x_min, l.y_min, l.cell, |c| Some(sums[c])))
}

/// The grid of nx × ny cells from (x_min, y_min) whose cell c (row-major) has the sums
/// `sums(c)` (`None`: nothing reached it).
fn grid_of_sums(nx: usize, ny: usize, x_min: f64, y_min: f64, cell: f64, sums: impl Fn(usize) -> Option<CellSums>) -> SeabedGrid {
    let n = nx * ny;
    let mut g = SeabedGrid {
        nx,
        ny,
        x_min,
        y_min,
        cell_size: cell,
        elevation: vec![f64::NAN; n],
        uncertainty: vec![f64::NAN; n],
        spread: vec![f64::NAN; n],
        hits: vec![0; n],
        reached: 0,
    };
    for c in 0..n {
        let Some(a) = sums(c) else { continue };
        g.hits[c] = a.hits;
        g.reached += usize::from(a.w > 0.0);
        if a.hits == 0 || !(a.w > 0.0) {
            continue;
        }
        let (z, u, s) = cell_estimate(&a);
        g.elevation[c] = z;
        g.uncertainty[c] = u;
        g.spread[c] = s;
    }
    g
}

/// (ẑ, u, s) of one cell's sums (the module doc's formulas).
fn cell_estimate(a: &CellSums) -> (f64, f64, f64) {
    let z = a.mean;
    let mean_var = a.w2v / (a.w * a.w);
    let n_eff = a.w * a.w / a.w2;
    let spread2 = if n_eff > 1.0 + 1e-9 { n_eff / (n_eff - 1.0) * a.m2.max(0.0) / a.w } else { f64::NAN };
    let relief2 = if spread2.is_finite() { beyond_noise(spread2, a.wv / a.w, (2.0 / (n_eff - 1.0)).sqrt()) } else { 0.0 };
    (z, (mean_var + relief2).sqrt(), spread2.sqrt())
}

/// The part of a variance estimate `v` that noise alone does not explain: beyond its noise
/// expectation `e` plus two standard errors (`rel_se` · e) of `v` under noise alone, else 0.
fn beyond_noise(v: f64, e: f64, rel_se: f64) -> f64 {
    (v - e * (1.0 + 2.0 * rel_se)).max(0.0)
}

/// The cell size, Gaussian width and search radius of a spec, checked (errors name the field).
fn kernel(spec: &GridSpec) -> Result<(f64, f64, f64), GridError> {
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
    Ok((cell, s, radius))
}

// ---------------------------------------------------------------------------------------------
// Mergeable sums on a lattice (survey grids over many runs)

/// The infinite lattice of cells a survey's sums are kept on: cell (i, j) (any integers) covers
/// `[ax + i·cell, ax + (i+1)·cell) × [ay + j·cell, ay + (j+1)·cell)`, (ax, ay) the anchor, with
/// the kernel's width and radius. Two sets of sums merge only on the same lattice.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lattice {
    pub cell_size: f64,
    /// (x, y) of cell (0, 0)'s lower corner: the spec's extent's (x_min, y_min), else (0, 0).
    pub anchor: [f64; 2],
    pub gaussian_width: f64,
    pub search_radius: f64,
}

impl Lattice {
    /// The lattice of a spec (checked as [`grid`] checks it).
    pub fn of(spec: &GridSpec) -> Result<Lattice, GridError> {
        let (cell_size, gaussian_width, search_radius) = kernel(spec)?;
        let anchor = match spec.extent {
            Some(e) => {
                if e.iter().any(|v| !v.is_finite()) || !(e[1] > e[0]) || !(e[3] > e[2]) {
                    return Err(GridError { field: "extent", reason: "must be [x_min, x_max, y_min, y_max] with x_max > x_min and y_max > y_min".into() });
                }
                [e[0], e[2]]
            }
            None => [0.0, 0.0],
        };
        Ok(Lattice { cell_size, anchor, gaussian_width, search_radius })
    }

    /// The lattice cell of a point.
    fn cell_of(&self, x: f64, y: f64) -> (i64, i64) {
        (((x - self.anchor[0]) / self.cell_size).floor() as i64, ((y - self.anchor[1]) / self.cell_size).floor() as i64)
    }

    /// Every lattice cell whose centre lies within the search radius of `p`, with its weight.
    fn reach(&self, p: &Sounding, mut f: impl FnMut(i64, i64, f64)) {
        let (cell, s, radius) = (self.cell_size, self.gaussian_width, self.search_radius);
        let reach = (radius / cell).ceil() as i64;
        let (ci, cj) = self.cell_of(p.x, p.y);
        for j in cj - reach..=cj + reach {
            for i in ci - reach..=ci + reach {
                let xc = self.anchor[0] + (i as f64 + 0.5) * cell;
                let yc = self.anchor[1] + (j as f64 + 0.5) * cell;
                let r2 = (p.x - xc).powi(2) + (p.y - yc).powi(2);
                if r2 <= radius * radius {
                    f(i, j, (-r2 / (2.0 * s * s)).exp());
                }
            }
        }
    }

    /// Why `other` is not this lattice (the first differing field), if it is not.
    pub fn mismatch(&self, other: &Lattice) -> Option<GridError> {
        let differ = |a: f64, b: f64| (a - b).abs() > 1e-9 * a.abs().max(b.abs()).max(1.0);
        let (field, a, b) = if differ(self.cell_size, other.cell_size) {
            ("cell_size", self.cell_size, other.cell_size)
        } else if differ(self.gaussian_width, other.gaussian_width) {
            ("gaussian_width", self.gaussian_width, other.gaussian_width)
        } else if differ(self.search_radius, other.search_radius) {
            ("search_radius", self.search_radius, other.search_radius)
        } else if differ(self.anchor[0], other.anchor[0]) || differ(self.anchor[1], other.anchor[1]) {
            let r = format!(
                "the lattice starts at {:?}, the one it is merged with at {:?} (the extent's lower corner): give the same extent, or none",
                other.anchor, self.anchor
            );
            return Some(GridError { field: "extent", reason: r });
        } else {
            return None;
        };
        Some(GridError { field, reason: format!("{b} m does not match the {a} m of the sums it is merged with: grids merge only on the same lattice") })
    }
}

/// A window of a lattice: cells (i0 .. i0 + nx, j0 .. j0 + ny).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Window {
    pub i0: i64,
    pub j0: i64,
    pub nx: usize,
    pub ny: usize,
}

impl Window {
    pub fn cells(&self) -> u64 {
        self.nx as u64 * self.ny as u64
    }
}

/// Mergeable sums of a set of soundings on a [`Lattice`], kept only for the cells a sounding
/// reached or lies in (sparse). [`GridSums::merge`] of the sums of two sets equals the sums of
/// their union, so a survey keeps one `GridSums` per run and grids any set of runs by merging
/// them ([`GridSums::window`]), without the soundings.
#[derive(Clone, Debug, PartialEq)]
pub struct GridSums {
    pub lattice: Lattice,
    /// Soundings added (finite ones).
    pub soundings: usize,
    /// By (j, i): row-major order.
    cells: std::collections::BTreeMap<(i64, i64), CellSums>,
}

impl GridSums {
    pub fn new(lattice: Lattice) -> GridSums {
        GridSums { lattice, soundings: 0, cells: Default::default() }
    }

    /// The sums of `soundings` (non-finite ones skipped, as [`grid`] skips them).
    pub fn of(lattice: Lattice, soundings: &[Sounding]) -> GridSums {
        let mut g = GridSums::new(lattice);
        g.add(soundings);
        g
    }

    /// Add soundings.
    pub fn add(&mut self, soundings: &[Sounding]) {
        for p in valid(soundings) {
            self.soundings += 1;
            let (i, j) = self.lattice.cell_of(p.x, p.y);
            self.cells.entry((j, i)).or_default().hits += 1;
            let v = p.sigma * p.sigma;
            let cells = &mut self.cells;
            self.lattice.reach(p, |i, j, w| cells.entry((j, i)).or_default().add(w, p.z, v));
        }
    }

    /// Merge another set's sums into these: the sums of the union. Refused, naming the field,
    /// when the lattices differ.
    pub fn merge(&mut self, other: &GridSums) -> Result<(), GridError> {
        if let Some(e) = self.lattice.mismatch(&other.lattice) {
            return Err(e);
        }
        self.soundings += other.soundings;
        for (k, c) in &other.cells {
            self.cells.entry(*k).or_default().merge(c);
        }
        Ok(())
    }

    /// Cells with sums kept.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The window of a grid over these sums: the extent on the lattice when given (its cells
    /// from the anchor), else the cells with a sounding inside padded by one cell (`None` when
    /// there are none).
    pub fn extent(&self, extent: Option<[f64; 4]>) -> Option<Window> {
        let cell = self.lattice.cell_size;
        if let Some(e) = extent {
            let i0 = ((e[0] - self.lattice.anchor[0]) / cell).round() as i64;
            let j0 = ((e[2] - self.lattice.anchor[1]) / cell).round() as i64;
            let nx = ((e[1] - e[0]) / cell).ceil().max(1.0) as usize;
            let ny = ((e[3] - e[2]) / cell).ceil().max(1.0) as usize;
            return Some(Window { i0, j0, nx, ny });
        }
        let mut b: Option<[i64; 4]> = None;
        for (&(j, i), _) in self.cells.iter().filter(|(_, c)| c.hits > 0) {
            let v = b.get_or_insert([i, i, j, j]);
            *v = [v[0].min(i), v[1].max(i), v[2].min(j), v[3].max(j)];
        }
        b.map(|[i0, i1, j0, j1]| Window { i0: i0 - 1, j0: j0 - 1, nx: (i1 - i0 + 3) as usize, ny: (j1 - j0 + 3) as usize })
    }

    /// The grid of a window (at most [`MAX_CELLS`] cells, the limit of one grid document):
    /// its x_min, y_min on the lattice, every layer as [`grid`] computes it.
    pub fn window(&self, w: Window) -> Result<SeabedGrid, GridError> {
        if w.cells() > MAX_CELLS as u64 || w.nx == 0 || w.ny == 0 {
            return Err(GridError {
                field: "cell_size",
                reason: format!("{}x{} cells exceed the limit of {MAX_CELLS} for one grid; ask for it in tiles, or use a larger cell size", w.nx, w.ny),
            });
        }
        let cell = self.lattice.cell_size;
        let x_min = self.lattice.anchor[0] + w.i0 as f64 * cell;
        let y_min = self.lattice.anchor[1] + w.j0 as f64 * cell;
        let mut dense: Vec<Option<CellSums>> = vec![None; w.nx * w.ny];
        for r in 0..w.ny {
            let j = w.j0 + r as i64;
            for (&(_, i), c) in self.cells.range((j, w.i0)..(j, w.i0 + w.nx as i64)) {
                dense[r * w.nx + (i - w.i0) as usize] = Some(*c);
            }
        }
        Ok(grid_of_sums(w.nx, w.ny, x_min, y_min, cell, |c| dense[c]))
    }
}

/// [`GridSums`] as JSON: the lattice, the sounding count and one array per sum over the kept
/// cells (`i`, `j` their lattice indices, row-major), every number as stored (f64 round trip).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridSumsJson {
    lattice: Lattice,
    soundings: usize,
    i: Vec<i64>,
    j: Vec<i64>,
    w: Vec<f64>,
    w2: Vec<f64>,
    mean: Vec<f64>,
    w2v: Vec<f64>,
    wv: Vec<f64>,
    m2: Vec<f64>,
    hits: Vec<u32>,
}

impl Serialize for GridSums {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let n = self.cells.len();
        let mut j = GridSumsJson {
            lattice: self.lattice,
            soundings: self.soundings,
            i: Vec::with_capacity(n),
            j: Vec::with_capacity(n),
            w: Vec::with_capacity(n),
            w2: Vec::with_capacity(n),
            mean: Vec::with_capacity(n),
            w2v: Vec::with_capacity(n),
            wv: Vec::with_capacity(n),
            m2: Vec::with_capacity(n),
            hits: Vec::with_capacity(n),
        };
        for (&(cj, ci), c) in &self.cells {
            j.i.push(ci);
            j.j.push(cj);
            j.w.push(c.w);
            j.w2.push(c.w2);
            j.mean.push(c.mean);
            j.w2v.push(c.w2v);
            j.wv.push(c.wv);
            j.m2.push(c.m2);
            j.hits.push(c.hits);
        }
        j.serialize(s)
    }
}

impl<'de> Deserialize<'de> for GridSums {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<GridSums, D::Error> {
        let j = GridSumsJson::deserialize(d)?;
        let n = j.i.len();
        let lens = [j.j.len(), j.w.len(), j.w2.len(), j.mean.len(), j.w2v.len(), j.wv.len(), j.m2.len(), j.hits.len()];
        if lens.iter().any(|l| *l != n) {
            return Err(serde::de::Error::custom(format!("every sum array must have the {n} cells of `i`")));
        }
        let mut cells = std::collections::BTreeMap::new();
        for k in 0..n {
            let c = CellSums { w: j.w[k], w2: j.w2[k], mean: j.mean[k], w2v: j.w2v[k], wv: j.wv[k], m2: j.m2[k], hits: j.hits[k] };
            if [c.w, c.w2, c.mean, c.w2v, c.wv, c.m2].iter().any(|v| !v.is_finite()) {
                return Err(serde::de::Error::custom(format!("cell ({}, {}) has a non-finite sum", j.i[k], j.j[k])));
            }
            cells.insert((j.j[k], j.i[k]), c);
        }
        Ok(GridSums { lattice: j.lattice, soundings: j.soundings, cells })
    }
}

/// The checked spec and the grid's extent (the soundings' box padded by a cell when absent).
fn layout(valid: &[&Sounding], spec: &GridSpec) -> Result<Layout, GridError> {
    let (cell, s, radius) = kernel(spec)?;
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
            for p in valid {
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
    Ok(Layout { nx, ny, x_min, y_min, cell, s, radius })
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
                let c = j * g.nx + i;
                let z = g.elevation[c];
                assert!((z - 2.0 * (i as f64 + 0.5)).abs() < 1e-9, "cell ({i},{j}) = {z}");
                // No noise: the uncertainty is the slope's spread under the kernel alone, the
                // same in every interior cell, 2 × the weighted std of x (≈ 2 × 0.3 m less the
                // truncation at 3 s).
                assert!((g.uncertainty[c] - g.spread[c]).abs() < 1e-12);
                assert!((g.uncertainty[c] - g.uncertainty[g.nx + 1]).abs() < 1e-9);
                assert!(g.uncertainty[c] > 2.0 * 0.3 * 0.9 && g.uncertainty[c] < 2.0 * 0.3, "{}", g.uncertainty[c]);
            }
        }
    }

    /// The module doc's formulas computed directly for one cell from every sounding (the
    /// reference the two-pass accumulation must match).
    fn direct(pts: &[Sounding], g: &SeabedGrid, sp: &GridSpec, i: usize, j: usize) -> (f64, f64, f64) {
        let (xc, yc) = g.centre(i, j);
        let s = sp.gaussian_width.unwrap_or(sp.cell_size);
        let radius = sp.search_radius.unwrap_or(3.0 * s);
        let near: Vec<(f64, &Sounding)> = pts
            .iter()
            .filter_map(|p| {
                let r2 = (p.x - xc).powi(2) + (p.y - yc).powi(2);
                (r2 <= radius * radius).then(|| ((-r2 / (2.0 * s * s)).exp(), p))
            })
            .collect();
        let sw: f64 = near.iter().map(|(w, _)| w).sum();
        let z = near.iter().map(|(w, p)| w * p.z).sum::<f64>() / sw;
        let sm2 = near.iter().map(|(w, p)| (w * p.sigma).powi(2)).sum::<f64>() / (sw * sw);
        let n_eff = sw * sw / near.iter().map(|(w, _)| w * w).sum::<f64>();
        let s2 = n_eff / (n_eff - 1.0) * near.iter().map(|(w, p)| w * (p.z - z).powi(2)).sum::<f64>() / sw;
        let noise2 = near.iter().map(|(w, p)| w * p.sigma * p.sigma).sum::<f64>() / sw;
        (z, (sm2 + (s2 - noise2 * (1.0 + 2.0 * (2.0 / (n_eff - 1.0)).sqrt())).max(0.0)).sqrt(), s2.sqrt())
    }

    /// Soundings of z = f(x, y) + N(0, σ²) at uniform random positions in [0, 10] × [0, 4].
    fn noisy(n: usize, sigma: f64, seed: u64, f: impl Fn(f64, f64) -> f64) -> Vec<Sounding> {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        (0..n)
            .map(|_| {
                let (x, y) = (rng.random_range(0.0..10.0), rng.random_range(0.0..4.0));
                Sounding { x, y, z: f(x, y) + noise.sample(&mut rng), sigma }
            })
            .collect()
    }

    #[test]
    fn every_layer_matches_the_direct_formulas() {
        let pts = noisy(600, 0.15, 7, |x, y| 20.0 + 0.3 * (1.3 * x).sin() + 0.1 * y);
        let sp = GridSpec { cell_size: 1.0, extent: Some([0.0, 10.0, 0.0, 4.0]), gaussian_width: Some(0.8), search_radius: Some(2.0) };
        let g = grid(&pts, &sp).unwrap();
        assert_eq!(g.filled(), 40);
        assert_eq!(g.hits.iter().map(|h| *h as usize).sum::<usize>(), 600, "every sounding in exactly one cell");
        for j in 0..g.ny {
            for i in 0..g.nx {
                let c = j * g.nx + i;
                let (z, u, s) = direct(&pts, &g, &sp, i, j);
                assert!((g.elevation[c] - z).abs() < 1e-9 && (g.uncertainty[c] - u).abs() < 1e-9 && (g.spread[c] - s).abs() < 1e-9, "cell ({i}, {j})");
                let inside = pts.iter().filter(|p| (p.x.floor() as usize, p.y.floor() as usize) == (i, j)).count();
                assert_eq!(g.hits[c] as usize, inside);
            }
        }
    }

    #[test]
    fn on_a_flat_seabed_the_uncertainty_is_the_std_of_the_mean_and_the_spread_the_noise() {
        // σ = 0.2 m noise, about 100 soundings per cell reaching it: the spread stays near σ,
        // the uncertainty is near σ / √n_eff (the std of the weighted mean), far below σ.
        let pts = noisy(4000, 0.2, 3, |_, _| 12.0);
        let g = grid(&pts, &spec(1.0)).unwrap();
        let filled: Vec<usize> = (0..g.nx * g.ny).filter(|c| g.elevation[*c].is_finite()).collect();
        let mean = |v: &[f64]| filled.iter().map(|c| v[*c]).sum::<f64>() / filled.len() as f64;
        let (u, s) = (mean(&g.uncertainty), mean(&g.spread));
        assert!((s - 0.2).abs() < 0.02, "spread {s}");
        assert!(u < 0.2 / 5.0 && u > 0.2 / 80.0, "uncertainty {u}");
    }

    /// Share of filled cells with |ẑ − truth(centre)| ≤ k·u, k = 1, 2, pooled over seeds.
    fn calibration(seeds: std::ops::Range<u64>, n: usize, sigma: f64, f: impl Fn(f64, f64) -> f64 + Copy, sp: &GridSpec) -> (f64, f64) {
        let (mut c1, mut c2, mut all) = (0usize, 0usize, 0usize);
        for seed in seeds {
            let g = grid(&noisy(n, sigma, seed, f), sp).unwrap();
            for j in 0..g.ny {
                for i in 0..g.nx {
                    let c = j * g.nx + i;
                    if !g.elevation[c].is_finite() {
                        continue;
                    }
                    let (x, y) = g.centre(i, j);
                    let e = (g.elevation[c] - f(x, y)).abs();
                    all += 1;
                    c1 += usize::from(e <= g.uncertainty[c]);
                    c2 += usize::from(e <= 2.0 * g.uncertainty[c]);
                }
            }
        }
        let (w1, w2) = (c1 as f64 / all as f64, c2 as f64 / all as f64);
        eprintln!("calibration over {all} cells: within 1u {w1:.3}, 2u {w2:.3}");
        (w1, w2)
    }

    #[test]
    fn a_flat_seabed_with_known_noise_is_calibrated_over_seeds() {
        // Gaussian errors of std u: 68 % within 1u, 95 % within 2u (the targets' 60–80 / 90–98 %).
        for (n, sigma) in [(400, 0.1), (2000, 0.5)] {
            let (w1, w2) = calibration(0..20, n, sigma, |_, _| 8.0, &spec(1.0));
            assert!((0.6..=0.8).contains(&w1) && (0.9..=0.98).contains(&w2), "n {n} σ {sigma}: within 1u {w1}, 2u {w2}");
        }
    }

    #[test]
    fn on_relief_the_seabed_spread_keeps_the_uncertainty_calibrated_where_the_mean_std_is_not() {
        // Relief of wavelength ≈ 4.8 m, 0.4 m amplitude, and little noise: the std of the mean
        // alone (σ / √n_eff ≈ 0.01 m) covers few cells; u adds the relief under the kernel.
        let relief = |x: f64, y: f64| 15.0 + 0.4 * (1.3 * x).sin() * (0.9 * y).cos();
        let (w1, w2) = calibration(0..10, 600, 0.05, relief, &spec(1.0));
        assert!(w1 >= 0.6 && w2 >= 0.9, "within 1u {w1}, 2u {w2}");
        // The same grids scored against σ_m alone (spread term off): far from calibrated.
        let mut inside = 0;
        let mut all = 0;
        for seed in 0..10 {
            let pts = noisy(600, 0.05, seed, relief);
            let g = grid(&pts, &spec(1.0)).unwrap();
            for j in 0..g.ny {
                for i in 0..g.nx {
                    let c = j * g.nx + i;
                    let (x, y) = g.centre(i, j);
                    let sm = direct_mean_std(&pts, &g, i, j);
                    all += 1;
                    inside += usize::from((g.elevation[c] - relief(x, y)).abs() <= sm);
                }
            }
        }
        assert!((inside as f64) < 0.4 * all as f64, "σ_m alone covers {inside} / {all}");
    }

    fn direct_mean_std(pts: &[Sounding], g: &SeabedGrid, i: usize, j: usize) -> f64 {
        let (xc, yc) = g.centre(i, j);
        let w: Vec<(f64, f64)> = pts
            .iter()
            .filter_map(|p| {
                let r2 = (p.x - xc).powi(2) + (p.y - yc).powi(2);
                (r2 <= 9.0).then(|| ((-r2 / 2.0).exp(), p.sigma))
            })
            .collect();
        let sw: f64 = w.iter().map(|(w, _)| w).sum();
        (w.iter().map(|(w, s)| (w * s).powi(2)).sum::<f64>()).sqrt() / sw
    }

    #[test]
    fn the_json_reader_reads_back_what_the_gridder_wrote() {
        let pts = noisy(50, 0.1, 1, |x, _| 3.0 + 0.1 * x);
        let g = grid(&pts, &spec(1.0)).unwrap();
        assert!(g.filled() < g.nx * g.ny, "some empty cells (nulls in the JSON)");
        let v = serde_json::to_value(&g).unwrap();
        assert!(v["elevation"].as_array().unwrap().iter().any(|e| e.is_null()));
        let back = SeabedGrid::from_json(&v).unwrap();
        let same = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan()));
        assert!(same(&back.elevation, &g.elevation) && same(&back.uncertainty, &g.uncertainty) && same(&back.spread, &g.spread));
        assert_eq!((back.hits, back.reached, back.nx), (g.hits.clone(), g.reached, g.nx));
        // A grid stored before `spread` / `reached` existed still reads.
        let mut old = v.clone();
        old.as_object_mut().unwrap().remove("spread");
        old.as_object_mut().unwrap().remove("reached");
        assert!(SeabedGrid::from_json(&old).unwrap().spread.is_empty());
        let mut bad = v.clone();
        bad["nx"] = serde_json::json!(g.nx + 1);
        assert!(SeabedGrid::from_json(&bad).unwrap_err().reason.contains("elevations"));
        bad = v.clone();
        bad.as_object_mut().unwrap().remove("hits");
        assert!(SeabedGrid::from_json(&bad).unwrap_err().reason.contains("hits"));
        bad = v;
        bad["elevation"][0] = serde_json::json!("deep");
        let e = SeabedGrid::from_json(&bad).unwrap_err();
        assert!(e.reason.contains("elevation"), "{e}");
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

    /// Layers equal to rounding (NaN where both are NaN).
    fn same_layers(a: &SeabedGrid, b: &SeabedGrid) {
        assert_eq!((a.nx, a.ny, a.hits.clone(), a.reached), (b.nx, b.ny, b.hits.clone(), b.reached));
        assert!((a.x_min - b.x_min).abs() < 1e-12 && (a.y_min - b.y_min).abs() < 1e-12);
        for (la, lb, name) in [(&a.elevation, &b.elevation, "elevation"), (&a.uncertainty, &b.uncertainty, "uncertainty"), (&a.spread, &b.spread, "spread")] {
            for (c, (x, y)) in la.iter().zip(lb).enumerate() {
                assert!((x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-9, "{name}[{c}]: {x} vs {y}");
            }
        }
    }

    /// Soundings of a relief with noise in a strip [x0, x0 + 10] × [0, 4] (a run's swath).
    fn strip(n: usize, x0: f64, seed: u64) -> Vec<Sounding> {
        let relief = |x: f64, y: f64| 15.0 + 0.4 * (1.3 * x).sin() * (0.9 * y).cos();
        noisy(n, 0.1, seed, |x, y| relief(x + x0, y)).into_iter().map(|p| Sounding { x: p.x + x0, ..p }).collect()
    }

    #[test]
    fn merged_run_sums_equal_the_union_gridded_once() {
        // Three overlapping strips (runs); the dense reference is `grid` of all soundings at once.
        let runs = [strip(500, 0.0, 11), strip(400, 6.0, 12), strip(300, 3.0, 13)];
        let sp = GridSpec { cell_size: 0.5, extent: None, gaussian_width: None, search_radius: None };
        let lattice = Lattice::of(&sp).unwrap();
        let sums: Vec<GridSums> = runs.iter().map(|r| GridSums::of(lattice, r)).collect();
        for upto in [2, 3] {
            let mut merged = sums[0].clone();
            for s in &sums[1..upto] {
                merged.merge(s).unwrap();
            }
            let all: Vec<Sounding> = runs[..upto].concat();
            assert_eq!(merged.soundings, all.len());
            let w = merged.extent(None).unwrap();
            let g = merged.window(w).unwrap();
            let extent = [g.x_min, g.x_min + g.nx as f64 * 0.5, g.y_min, g.y_min + g.ny as f64 * 0.5];
            let reference = grid(&all, &GridSpec { extent: Some(extent), ..sp.clone() }).unwrap();
            same_layers(&g, &reference);
            assert!(g.filled() > 100, "{} filled", g.filled());
            // The soundings' own box padded by one cell, on the lattice.
            let (xmin, xmax) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.x), b.max(p.x)));
            assert!(g.x_min <= xmin - 0.5 + 1e-12 && g.x_min > xmin - 1.0 && g.x_min + g.nx as f64 * 0.5 >= xmax + 0.5);
        }
        // Order does not matter: (c + a) + b equals (a + b) + c.
        let mut abc = sums[0].clone();
        abc.merge(&sums[1]).unwrap();
        abc.merge(&sums[2]).unwrap();
        let mut cab = sums[2].clone();
        cab.merge(&sums[0]).unwrap();
        cab.merge(&sums[1]).unwrap();
        let w = abc.extent(None).unwrap();
        same_layers(&abc.window(w).unwrap(), &cab.window(w).unwrap());
        // A window (tile) is the whole grid's cells there.
        let whole = abc.window(w).unwrap();
        let tile = abc.window(Window { i0: w.i0 + 3, j0: w.j0 + 2, nx: 7, ny: 5 }).unwrap();
        for r in 0..5 {
            for c in 0..7 {
                let (a, b) = (tile.elevation[r * 7 + c], whole.elevation[(r + 2) * whole.nx + c + 3]);
                assert!((a.is_nan() && b.is_nan()) || a == b, "tile ({c}, {r})");
                assert_eq!(tile.hits[r * 7 + c], whole.hits[(r + 2) * whole.nx + c + 3]);
            }
        }
        assert_eq!((tile.x_min, tile.y_min), (whole.x_min + 1.5, whole.y_min + 1.0));
    }

    #[test]
    fn a_given_extent_anchors_the_lattice_and_equals_the_dense_grid() {
        let pts = strip(600, 0.0, 21);
        let sp = GridSpec { cell_size: 1.0, extent: Some([-2.0, 12.0, -1.0, 5.0]), gaussian_width: Some(0.8), search_radius: Some(2.0) };
        let lattice = Lattice::of(&sp).unwrap();
        assert_eq!(lattice.anchor, [-2.0, -1.0]);
        let (a, b) = pts.split_at(250);
        let mut s = GridSums::of(lattice, a);
        s.merge(&GridSums::of(lattice, b)).unwrap();
        let w = s.extent(sp.extent).unwrap();
        assert_eq!(w, Window { i0: 0, j0: 0, nx: 14, ny: 6 });
        same_layers(&s.window(w).unwrap(), &grid(&pts, &sp).unwrap());
    }

    #[test]
    fn sums_on_other_lattices_are_refused_naming_the_field_and_json_round_trips() {
        let pts = strip(100, 0.0, 31);
        let sp = GridSpec { cell_size: 1.0, extent: None, gaussian_width: None, search_radius: None };
        let mut s = GridSums::of(Lattice::of(&sp).unwrap(), &pts);
        let other = |sp: GridSpec| GridSums::of(Lattice::of(&sp).unwrap(), &pts);
        assert_eq!(s.merge(&other(GridSpec { cell_size: 2.0, ..sp.clone() })).unwrap_err().field, "cell_size");
        assert_eq!(s.merge(&other(GridSpec { gaussian_width: Some(0.5), ..sp.clone() })).unwrap_err().field, "gaussian_width");
        assert_eq!(s.merge(&other(GridSpec { extent: Some([0.5, 10.0, 0.0, 4.0]), ..sp.clone() })).unwrap_err().field, "extent");
        assert_eq!(s.soundings, 100, "a refused merge changes nothing");
        let v = serde_json::to_value(&s).unwrap();
        let back: GridSums = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(back, s, "every sum round-trips exactly");
        let mut bad = v;
        bad["w"].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<GridSums>(bad).unwrap_err().to_string().contains("cells of `i`"));
        // More cells than one grid document holds: refused, naming the cell size.
        let e = s.window(Window { i0: 0, j0: 0, nx: 3000, ny: 3000 }).unwrap_err();
        assert_eq!(e.field, "cell_size");
    }

    /// A 1-hour lawnmower survey's soundings: 10 lines × 250 m, 5 m apart, 0.7 m/s, five beams
    /// (nadir and four Janus footprints ±2 m across and along) at 5.26 Hz: 94 700 soundings,
    /// one run per line.
    fn one_hour_survey() -> Vec<Vec<Sounding>> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noise = Normal::new(0.0, 0.1).unwrap();
        let (rate, speed, per_line) = (5.26, 0.7, 360.0);
        let seabed = |x: f64, y: f64| 20.0 + 0.5 * (0.05 * x).sin() * (0.2 * y).cos();
        (0..10)
            .map(|l| {
                let y0 = 5.0 * l as f64;
                let n = (per_line * rate) as usize;
                let mut v = Vec::with_capacity(5 * n);
                for k in 0..n {
                    let x = (k as f64 / rate) * speed * if l % 2 == 0 { 1.0 } else { -1.0 } + if l % 2 == 0 { 0.0 } else { 252.0 };
                    for (dx, dy) in [(0.0, 0.0), (2.0, 2.0), (-2.0, 2.0), (-2.0, -2.0), (2.0, -2.0)] {
                        let (px, py) = (x + dx, y0 + dy);
                        v.push(Sounding { x: px, y: py, z: seabed(px, py) + noise.sample(&mut rng), sigma: 0.1 });
                    }
                }
                v
            })
            .collect()
    }

    #[test]
    #[ignore = "timing (docs/benchmarks.md): cargo test -p sdpgd-estimator --lib one_hour -- --ignored --nocapture"]
    fn a_one_hour_survey_grids_in_seconds() {
        let runs = one_hour_survey();
        let all: Vec<Sounding> = runs.concat();
        for cell in [1.0, 0.5, 0.25] {
            let sp = GridSpec { cell_size: cell, extent: None, gaussian_width: None, search_radius: None };
            let t = std::time::Instant::now();
            let g = grid(&all, &sp).unwrap();
            let dense = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            let lattice = Lattice::of(&sp).unwrap();
            let parts: Vec<GridSums> = runs.iter().map(|r| GridSums::of(lattice, r)).collect();
            let sums = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            let mut merged = parts[0].clone();
            for p in &parts[1..] {
                merged.merge(p).unwrap();
            }
            let w = merged.extent(None).unwrap();
            let m = merged.window(w).unwrap();
            let merge = t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            let mut added = merged.clone();
            added.merge(&parts[9]).unwrap();
            let one = t.elapsed().as_secs_f64();
            eprintln!(
                "cell {cell} m: {} soundings, {} × {} cells ({} filled): grid {dense:.3} s; per-run sums of 10 runs {sums:.3} s ({} cells kept), merge + window {merge:.3} s; one more run merged {one:.3} s",
                all.len(), g.nx, g.ny, g.filled(), parts.iter().map(GridSums::len).sum::<usize>()
            );
            assert_eq!(m.filled(), g.filled());
            assert!(dense + sums + merge < 60.0, "a 1-hour survey must grid in seconds");
        }
    }
}
