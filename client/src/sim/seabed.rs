//! Seabed height fields built the way the thesis built its seabeds in Blender: a *Noise Texture*
//! (fractal Perlin noise with *Scale* 0.22, *Detail* 10, *Roughness* 0.5 and a *Distortion*
//! level, the `S0.22_D10_R0.5_D<level>` in its bag names) displacing a flat plane, which Gazebo
//! then ray-casts as a mesh.
//!
//! Heights are world **z of the seabed** in NED (positive down, metres): the seabed under a
//! vehicle at depth z is `height(x, y) > z`.
//!
//! ## Construction
//!
//! Blender's noise texture (Cycles `noise_texture_3d`, Blender ≥ 2.81) on a plane at object
//! z = 0, with the noise crate's Perlin noise (`noise::Perlin`, `noise::Fbm`) for Blender's:
//!
//! ```text
//! p    = (S·x + o_x, S·y + o_y, 0)                          texture coordinates, S = scale
//! q    = p + w·D · (n₁(p), n₂(p), n₃(p))                     distortion: domain warp by D levels
//! h    = mean_depth − A(D) · fbm(q)                          A(D): relief amplitude, m
//! fbm  = Σ_{i=0..detail} R^i · n₀(2^i q) / Σ_{i=0..detail} R^i   detail+1 octaves, R = roughness
//! A(D) = A∞ · (1 − (1 − a₀) · exp(−D / D_A))                 A∞ = relief, a₀ = relief_at_zero,
//!                                                            D_A = relief_rise
//! ```
//!
//! n₀..n₃ are single-octave 3-D Perlin noises (values in [−1, 1]) with their own seeds (Blender:
//! one noise at offset points), the offset (o_x, o_y) is drawn from the seed (where the survey
//! lies in the texture), and `w` is the warp per level (1 texture unit in Blender). The minus
//! sign makes positive noise a hill (smaller z). The true surface used for ray casting and
//! ground truth is the **bilinear interpolation of a regular grid** of these heights (like the
//! mesh Gazebo ray-casts against); [`Seabed::height_analytic`] is the noise itself, for tests.
//!
//! Every level is this one formula at a different D: nothing is tabulated per level, and any
//! level in 0..=12 (or any other seed) is as valid as the five the recordings have.
//!
//! ## Calibration on the shared recordings (`sdpgd seabed-stats`)
//!
//! Scale, warp and amplitude were set so that the mean statistics of eight simulated straight
//! runs per level match the recorded ones (`docs/validation.md`, section *Seabeds*), by hand
//! over a handful of trial values, not by an optimiser:
//!
//! - **scale** 0.08 texture units per metre, not the thesis' 0.22: the thesis' *Scale*
//!   multiplied Blender object coordinates whose size in metres is not recorded, and at
//!   0.22 per metre the unwarped relief would decorrelate within 2 m (γ-ratio 0.9 at 2 m), where
//!   the recorded D0 seabed has 0.54. The D0 semivariogram alone sets it.
//! - **warp_per_level** 0.5 texture units per level, not Blender's 1: at 1, D2 is already as
//!   rough as the recorded D4 (γ-ratio 0.33 / 0.83 vs 0.21 / 0.58 recorded). The D2–D10 shapes
//!   set it.
//! - **relief** A∞ = 4.8 m with **relief_at_zero** a₀ = 0.56 and **relief_rise** D_A = 1 level:
//!   the recorded D0 seabed has about half the relief of the warped ones (0.47 m vs 0.83–0.99
//!   m), which the construction alone does not give (the lattice-plane effect is about 12 % of
//!   the std). This is an empirical law, not Blender's: a constant amplitude at every level but
//!   the unwarped one, reached within the first level (D_A is not determined by the recordings,
//!   which have no level between 0 and 2).
//!
//! ## What each parameter does to the along-track statistics
//!
//! (relief std σ_z of the detrended depth-beam range, γ-ratio sqrt(γ(h)/σ_z²); see
//! `crate::seabed_stats`; the numbers of the shared recordings and of this generator are in
//! `docs/validation.md`, section *Seabeds*.)
//!
//! - **relief**, **relief_at_zero**, **relief_rise**: the amplitude only. σ_z ∝ A(D); the
//!   γ-ratios do not depend on it. (Blender's displacement *Strength* the thesis used is not
//!   recorded.)
//! - **distortion** D (with **warp_per_level** w): the shape. The warp's gradient is about w·D,
//!   so the texture is stretched and squeezed by factors up to about 1 + w·D and the correlation
//!   length falls from about 1/S (≈ 12 m lattice) at D0 to about a metre at D ≥ 7: both
//!   γ-ratios rise with D towards 1. The third warp component lifts the surface off the noise's
//!   lattice plane z = 0 (where Perlin noise is about 12 % weaker), as in Blender.
//! - **scale** S: lengths. Every along-track distance scales with 1/S; γ-ratios at fixed lags
//!   rise with S.
//! - **roughness** R and **detail**: the fractal's small scales. Octave i has relative
//!   amplitude R^i at wavelength (1/S)/2^i; R = 0.5 (the thesis') keeps the slope spectrum
//!   flat, a larger R roughens the short lags (γ-ratio at 0.5 m) more than the long ones.
//!   Octaves shorter than the grid `resolution` are averaged away by the bilinear surface, so
//!   detail above about 6 (wavelength 12.5 m / 2^6 ≈ 0.2 m) changes nothing measurable.
//! - **resolution**: the mesh spacing; it low-passes below about two cells.
//! - **mean_depth**: the datum only (none of the statistics).

use noise::{Fbm, MultiFractal, NoiseFn, Perlin};
use serde::{Deserialize, Serialize};

use super::SimError;

/// Highest distortion level.
pub const MAX_DISTORTION: u8 = 12;

/// Highest *Detail* (Blender clamps its fractal to 15, i.e. 16 octaves).
pub const MAX_DETAIL: usize = 15;

/// Seabed parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SeabedParams {
    /// Seed of the Perlin noises and of the texture offset (the same seed and parameters give
    /// the same seabed).
    pub seed: u32,
    /// Distortion level 0 (unwarped) ..= 12 (strongly warped): the thesis' *Distortion*.
    pub distortion: u8,
    /// Mean seabed depth (NED z), m. Default 10 m: 5 m below a vehicle at 5 m depth.
    pub mean_depth: f64,
    /// Noise *Scale*: texture coordinates per metre (0.08, calibrated; the thesis' 0.22 was per
    /// Blender object unit, see the module docs).
    pub scale: f64,
    /// Noise *Detail*: the fractal has `detail + 1` octaves, as in Blender (10 as in the thesis).
    pub detail: usize,
    /// Noise *Roughness*: amplitude ratio between octaves (0.5 as in the thesis).
    pub roughness: f64,
    /// Relief amplitude A∞ of the warped levels, m: the height of an fBm value of 1 (Blender:
    /// half the displacement *Strength* at mid-level 0.5). Calibrated on the shared recordings.
    pub relief: f64,
    /// Relief amplitude at level 0 as a fraction a₀ of `relief` (0.56, calibrated).
    pub relief_at_zero: f64,
    /// Levels D_A over which the amplitude rises from a₀·A∞ to A∞.
    pub relief_rise: f64,
    /// Domain warp per distortion level w, texture units (Blender: 1; calibrated: 0.5).
    pub warp_per_level: f64,
    /// Grid spacing of the ray-cast surface, m.
    pub resolution: f64,
}

impl Default for SeabedParams {
    fn default() -> Self {
        SeabedParams {
            seed: 0,
            distortion: 4,
            mean_depth: 10.0,
            scale: 0.08,
            detail: 10,
            roughness: 0.5,
            relief: 4.8,
            relief_at_zero: 0.56,
            relief_rise: 1.0,
            warp_per_level: 0.5,
            resolution: 0.2,
        }
    }
}

impl SeabedParams {
    /// Check every field; errors name the field (prefixed with `field`).
    pub fn validate(&self, field: &str) -> Result<(), SimError> {
        if self.distortion > MAX_DISTORTION {
            return Err(SimError::new(format!("{field}.distortion"), format!("must be 0..={MAX_DISTORTION}, got {}", self.distortion)));
        }
        if !(self.mean_depth.is_finite()) {
            return Err(SimError::new(format!("{field}.mean_depth"), "must be finite"));
        }
        if !(self.scale.is_finite() && self.scale > 0.0 && self.scale <= 100.0) {
            return Err(SimError::new(format!("{field}.scale"), "must be in (0, 100] texture units per metre"));
        }
        if self.detail > MAX_DETAIL {
            return Err(SimError::new(format!("{field}.detail"), format!("must be 0..={MAX_DETAIL} (detail + 1 octaves)")));
        }
        if !(self.roughness.is_finite() && self.roughness > 0.0 && self.roughness < 1.0) {
            return Err(SimError::new(format!("{field}.roughness"), "must be in (0, 1)"));
        }
        if !(self.relief.is_finite() && self.relief >= 0.0 && self.relief <= 100.0) {
            return Err(SimError::new(format!("{field}.relief"), "must be in [0, 100] m"));
        }
        if !(self.relief_at_zero.is_finite() && self.relief_at_zero >= 0.0 && self.relief_at_zero <= 10.0) {
            return Err(SimError::new(format!("{field}.relief_at_zero"), "must be in [0, 10] (a fraction of relief)"));
        }
        if !(self.relief_rise.is_finite() && self.relief_rise > 0.0 && self.relief_rise <= 100.0) {
            return Err(SimError::new(format!("{field}.relief_rise"), "must be in (0, 100] levels"));
        }
        if !(self.warp_per_level.is_finite() && self.warp_per_level >= 0.0 && self.warp_per_level <= 100.0) {
            return Err(SimError::new(format!("{field}.warp_per_level"), "must be in [0, 100] texture units"));
        }
        if !(self.resolution.is_finite() && self.resolution >= 0.01 && self.resolution <= 5.0) {
            return Err(SimError::new(format!("{field}.resolution"), "must be in [0.01, 5] m"));
        }
        Ok(())
    }

    /// A stable identifier of this seabed (runs with the same id crossed the same seabed).
    pub fn id(&self) -> String {
        format!(
            "blender-fbm-seed{}-S{}-D{}-R{}-dist{}-warp{}-mean{}-relief{}-{}-{}",
            self.seed,
            self.scale,
            self.detail,
            self.roughness,
            self.distortion,
            self.warp_per_level,
            self.mean_depth,
            self.relief,
            self.relief_at_zero,
            self.relief_rise
        )
    }

    /// The relief amplitude A(D) at this level, m.
    pub fn relief_amplitude(&self) -> f64 {
        let d = self.distortion as f64;
        self.relief * (1.0 - (1.0 - self.relief_at_zero) * (-d / self.relief_rise).exp())
    }
}

/// Rectangular area `[x_min, x_max] × [y_min, y_max]`, m (world NED).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Extent {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
}

/// The noise field (no grid): the analytic height.
struct NoiseField {
    params: SeabedParams,
    /// Where the survey's origin lies in the texture (texture units).
    offset: [f64; 2],
    /// A(D), m.
    amplitude: f64,
    fbm: Fbm<Perlin>,
    warp: [Perlin; 3],
}

/// SplitMix64: a seed → well-mixed 64 bits.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl NoiseField {
    fn new(params: &SeabedParams) -> Self {
        let s = params.seed;
        let octaves = params.detail + 1;
        // Each octave its own seed (the noise crate's way; Blender reuses one noise), wrapping
        // so that any u32 seed works.
        let sources: Vec<Perlin> = (0..octaves).map(|i| Perlin::new(s.wrapping_mul(31).wrapping_add(i as u32))).collect();
        let fbm = Fbm::<Perlin>::new(0)
            .set_octaves(octaves)
            .set_frequency(1.0)
            .set_lacunarity(2.0)
            .set_persistence(params.roughness)
            .set_sources(sources);
        let warp_seed = |k: u32| Perlin::new(splitmix(((s as u64) << 8) | k as u64) as u32);
        // A texture offset in [0, 1024)² texture units from the seed: the same seed is the same
        // place, different seeds sample the lattice at every sub-cell position.
        let bits = splitmix(s as u64 ^ 0x5EAB_ED00);
        let offset = [(bits & 0xFFFF_FFFF) as f64 / 4_194_304.0, (bits >> 32) as f64 / 4_194_304.0];
        NoiseField { params: params.clone(), offset, amplitude: params.relief_amplitude(), fbm, warp: [warp_seed(1), warp_seed(2), warp_seed(3)] }
    }

    fn height(&self, x: f64, y: f64) -> f64 {
        let p = &self.params;
        let pt = [p.scale * x + self.offset[0], p.scale * y + self.offset[1], 0.0];
        let w = p.warp_per_level * p.distortion as f64;
        let q = if w == 0.0 {
            pt
        } else {
            [pt[0] + w * self.warp[0].get(pt), pt[1] + w * self.warp[1].get(pt), pt[2] + w * self.warp[2].get(pt)]
        };
        p.mean_depth - self.amplitude * self.fbm.get(q)
    }
}

/// A seabed: the noise field sampled on a grid, bilinear in between.
pub struct Seabed {
    params: SeabedParams,
    field: NoiseField,
    extent: Extent,
    nx: usize,
    ny: usize,
    /// Heights, row-major: `z[j * nx + i]` at (x_min + i·res, y_min + j·res).
    z: Vec<f64>,
}

impl std::fmt::Debug for Seabed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Seabed").field("params", &self.params).field("extent", &self.extent).field("nx", &self.nx).field("ny", &self.ny).finish()
    }
}

/// Largest grid the simulator builds (nodes).
const MAX_GRID_NODES: usize = 20_000_000;

impl Seabed {
    /// Build the seabed over `extent` (grown to whole grid cells).
    pub fn new(params: &SeabedParams, extent: Extent) -> Result<Seabed, SimError> {
        params.validate("seabed")?;
        if !(extent.x_min.is_finite() && extent.x_max.is_finite() && extent.y_min.is_finite() && extent.y_max.is_finite())
            || extent.x_max <= extent.x_min
            || extent.y_max <= extent.y_min
        {
            return Err(SimError::new("seabed.extent", "must be finite with x_max > x_min and y_max > y_min"));
        }
        let res = params.resolution;
        let nx = ((extent.x_max - extent.x_min) / res).ceil() as usize + 1;
        let ny = ((extent.y_max - extent.y_min) / res).ceil() as usize + 1;
        if nx.saturating_mul(ny) > MAX_GRID_NODES {
            return Err(SimError::new(
                "seabed.resolution",
                format!("the area needs a {nx}×{ny} grid, over the limit of {MAX_GRID_NODES} nodes; use a coarser resolution"),
            ));
        }
        let extent = Extent { x_max: extent.x_min + (nx - 1) as f64 * res, y_max: extent.y_min + (ny - 1) as f64 * res, ..extent };
        let field = NoiseField::new(params);
        let mut z = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            let y = extent.y_min + j as f64 * res;
            for i in 0..nx {
                z.push(field.height(extent.x_min + i as f64 * res, y));
            }
        }
        Ok(Seabed { params: params.clone(), field, extent, nx, ny, z })
    }

    /// The parameters.
    pub fn params(&self) -> &SeabedParams {
        &self.params
    }

    /// The gridded area.
    pub fn extent(&self) -> Extent {
        self.extent
    }

    /// Grid size (nodes along x, along y).
    pub fn grid_size(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Grid node heights, row-major (`[j * nx + i]`).
    pub fn grid(&self) -> &[f64] {
        &self.z
    }

    /// The noise field itself at (x, y) (not interpolated).
    pub fn height_analytic(&self, x: f64, y: f64) -> f64 {
        self.field.height(x, y)
    }

    /// Seabed z at (x, y): bilinear on the grid; outside the grid, the analytic field.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let res = self.params.resolution;
        let fx = (x - self.extent.x_min) / res;
        let fy = (y - self.extent.y_min) / res;
        if !(fx >= 0.0 && fy >= 0.0 && fx <= (self.nx - 1) as f64 && fy <= (self.ny - 1) as f64) {
            return self.field.height(x, y);
        }
        let i = (fx.floor() as usize).min(self.nx - 2);
        let j = (fy.floor() as usize).min(self.ny - 2);
        let a = fx - i as f64;
        let b = fy - j as f64;
        let z00 = self.z[j * self.nx + i];
        let z10 = self.z[j * self.nx + i + 1];
        let z01 = self.z[(j + 1) * self.nx + i];
        let z11 = self.z[(j + 1) * self.nx + i + 1];
        (1.0 - b) * ((1.0 - a) * z00 + a * z10) + b * ((1.0 - a) * z01 + a * z11)
    }

    /// Distance along the unit world direction `dir` from `origin` to the first seabed crossing,
    /// up to `max_range`; `None` when there is no return (the beam misses within range, or the
    /// origin is already below the seabed).
    ///
    /// Marches in steps of at most a tenth of a grid cell, then bisects the bracket to 1e-10 m.
    pub fn ray_cast(&self, origin: [f64; 3], dir: [f64; 3], max_range: f64) -> Option<f64> {
        let f = |s: f64| origin[2] + s * dir[2] - self.height(origin[0] + s * dir[0], origin[1] + s * dir[1]);
        let f0 = f(0.0);
        if !(f0 < 0.0) {
            return None;
        }
        let ds = (self.params.resolution * 0.1).min(0.05);
        let mut s0 = 0.0;
        while s0 < max_range {
            let s1 = (s0 + ds).min(max_range);
            if f(s1) >= 0.0 {
                let (mut lo, mut hi) = (s0, s1);
                while hi - lo > 1e-10 {
                    let mid = 0.5 * (lo + hi);
                    if f(mid) >= 0.0 {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                return Some(0.5 * (lo + hi));
            }
            s0 = s1;
        }
        None
    }

    /// Roughness measures over the grid: (RMS deviation from the mean height, RMS slope).
    pub fn roughness(&self) -> (f64, f64) {
        let n = self.z.len() as f64;
        let mean = self.z.iter().sum::<f64>() / n;
        let rms = (self.z.iter().map(|z| (z - mean).powi(2)).sum::<f64>() / n).sqrt();
        let res = self.params.resolution;
        let mut s2 = 0.0;
        let mut count = 0usize;
        for j in 0..self.ny - 1 {
            for i in 0..self.nx - 1 {
                let z = self.z[j * self.nx + i];
                let gx = (self.z[j * self.nx + i + 1] - z) / res;
                let gy = (self.z[(j + 1) * self.nx + i] - z) / res;
                s2 += gx * gx + gy * gy;
                count += 1;
            }
        }
        (rms, (s2 / count.max(1) as f64).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area() -> Extent {
        Extent { x_min: -10.0, x_max: 70.0, y_min: -20.0, y_max: 20.0 }
    }

    #[test]
    fn zero_relief_is_flat() {
        let sb = Seabed::new(&SeabedParams { relief: 0.0, distortion: 7, ..Default::default() }, area()).unwrap();
        assert!(sb.grid().iter().all(|&z| z == 10.0));
        assert_eq!(sb.roughness(), (0.0, 0.0));
    }

    #[test]
    fn warp_roughens_without_scaling_the_amplitude() {
        // RMS slope grows with the level; RMS height stays of the order of the relief amplitude.
        let mut last_slope = 0.0;
        let p = SeabedParams::default();
        for d in [0u8, 2, 4, 8, 12] {
            let sb = Seabed::new(&SeabedParams { distortion: d, seed: 7, ..p.clone() }, area()).unwrap();
            let (rms, slope) = sb.roughness();
            assert!(slope > last_slope, "distortion {d}: RMS slope {slope} not above {last_slope}");
            let a = SeabedParams { distortion: d, ..p.clone() }.relief_amplitude();
            assert!(rms > 0.1 * a && rms < 0.6 * a, "distortion {d}: RMS height {rms} for relief amplitude {a}");
            last_slope = slope;
        }
    }

    /// Semivariogram ratio sqrt(γ(h)/var) of grid lines along x (`along_x`) or y, lag in nodes.
    fn gamma_ratio(sb: &Seabed, along_x: bool, lag: usize) -> f64 {
        let (nx, ny) = sb.grid_size();
        let z = sb.grid();
        let at = |line: usize, k: usize| if along_x { z[line * nx + k] } else { z[k * nx + line] };
        let (lines, len) = if along_x { (ny, nx) } else { (nx, ny) };
        let (mut g, mut v, mut n, mut m) = (0.0, 0.0, 0usize, 0usize);
        for line in (0..lines).step_by(5) {
            let mean = (0..len).map(|k| at(line, k)).sum::<f64>() / len as f64;
            for k in 0..len {
                v += (at(line, k) - mean).powi(2);
                m += 1;
                if k + lag < len {
                    g += 0.5 * (at(line, k + lag) - at(line, k)).powi(2);
                    n += 1;
                }
            }
        }
        ((g / n as f64) / (v / m as f64)).sqrt()
    }

    #[test]
    fn statistics_are_the_same_across_and_along_track() {
        // A square area: the construction is isotropic, so lines along x and along y agree.
        let square = Extent { x_min: 0.0, x_max: 60.0, y_min: 0.0, y_max: 60.0 };
        for d in [0u8, 4, 10] {
            let (mut ax, mut ay) = ([0.0; 2], [0.0; 2]);
            for seed in 1..=3 {
                let sb = Seabed::new(&SeabedParams { distortion: d, seed, ..Default::default() }, square).unwrap();
                for (j, lag) in [3usize, 10].into_iter().enumerate() {
                    ax[j] += gamma_ratio(&sb, true, lag) / 3.0;
                    ay[j] += gamma_ratio(&sb, false, lag) / 3.0;
                }
            }
            for j in 0..2 {
                assert!((ax[j] - ay[j]).abs() < 0.1, "distortion {d}: γ-ratio along x {ax:?}, along y {ay:?}");
            }
        }
    }

    #[test]
    fn bilinear_matches_nodes_and_field() {
        let sb = Seabed::new(&SeabedParams { distortion: 6, seed: 3, ..Default::default() }, area()).unwrap();
        let (nx, _) = sb.grid_size();
        let e = sb.extent();
        let res = sb.params().resolution;
        // At nodes, the field (up to rounding of the node coordinates).
        for (i, j) in [(0usize, 0usize), (17, 5), (nx - 1, 3)] {
            let (x, y) = (e.x_min + i as f64 * res, e.y_min + j as f64 * res);
            assert!((sb.height(x, y) - sb.grid()[j * nx + i]).abs() < 1e-9);
            assert!((sb.height(x, y) - sb.height_analytic(x, y)).abs() < 1e-12);
        }
        // In between, the interpolation error shrinks with the grid spacing (the warped field
        // has detail below any fixed spacing, so only convergence is a property).
        let err = |res: f64| {
            let p = SeabedParams { distortion: 6, seed: 3, resolution: res, ..Default::default() };
            let sb = Seabed::new(&p, Extent { x_min: 0.0, x_max: 20.0, y_min: -2.0, y_max: 2.0 }).unwrap();
            let mut e2 = 0.0;
            for k in 0..400 {
                let (x, y) = (0.173 + 0.049 * k as f64, -1.0 + 0.0051 * k as f64);
                e2 += (sb.height(x, y) - sb.height_analytic(x, y)).powi(2);
            }
            (e2 / 400.0).sqrt()
        };
        let (coarse, fine) = (err(0.2), err(0.02));
        assert!(fine < 0.2 * coarse, "RMS interpolation error {coarse} at 0.2 m, {fine} at 0.02 m");
    }

    #[test]
    fn ray_cast_flat_is_geometry() {
        let sb = Seabed::new(&SeabedParams { relief: 0.0, mean_depth: 12.0, ..Default::default() }, area()).unwrap();
        let c = 30f64.to_radians().cos();
        let s = 30f64.to_radians().sin();
        let r = sb.ray_cast([3.0, 1.0, 5.0], [s, 0.0, c], 50.0).unwrap();
        assert!((r - 7.0 / c).abs() < 1e-8, "{r}");
        assert!(sb.ray_cast([3.0, 1.0, 5.0], [1.0, 0.0, 0.0], 50.0).is_none(), "horizontal beam never returns");
        assert!(sb.ray_cast([3.0, 1.0, 5.0], [s, 0.0, c], 5.0).is_none(), "out of range");
    }

    #[test]
    fn validation_names_fields() {
        let e = Seabed::new(&SeabedParams { distortion: 13, ..Default::default() }, area()).unwrap_err();
        assert_eq!(e.field, "seabed.distortion");
        let e = Seabed::new(&SeabedParams::default(), Extent { x_min: 1.0, x_max: 0.0, y_min: 0.0, y_max: 1.0 }).unwrap_err();
        assert_eq!(e.field, "seabed.extent");
    }
}
