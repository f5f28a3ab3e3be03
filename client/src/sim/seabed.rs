//! Seabed height fields from fractal Perlin noise with domain warping ("distortion"), built the
//! way the thesis built its seabeds in Blender (noise texture with *Scale* 0.22, *Detail* 10,
//! *Roughness* 0.5 and a *Distortion* level, the `S0.22_D10_R0.5_D<level>` in its bag names).
//!
//! Heights are world **z of the seabed** in NED (positive down, metres): the seabed under a
//! vehicle at depth z is `height(x, y) > z`.
//!
//! Construction, with texture coordinates q = scale·(x, y):
//!
//! ```text
//! q'   = q + D · (n₁(q), n₂(q))            domain warp ("distortion" D = 0..12), n₁,n₂ fBm (4 octaves)
//! h    = mean_depth − A(D) · fbm(q')       fbm: `detail` octaves, persistence = roughness, lacunarity 2
//! A(D) = relief_per_level · D               relief amplitude, m
//! ```
//!
//! so level 0 is flat sand at `mean_depth`, and higher levels are both higher and more warped
//! (chaotic). The minus sign makes positive noise a hill (smaller z). The true surface used for
//! ray casting and ground truth is the **bilinear interpolation of a regular grid** of these
//! heights (like the triangle mesh Gazebo ray-casts against); [`Seabed::height_analytic`] is the
//! noise itself, for tests.

use noise::{Fbm, MultiFractal, NoiseFn, Perlin};
use serde::{Deserialize, Serialize};

use super::SimError;

/// Highest distortion level.
pub const MAX_DISTORTION: u8 = 12;

/// Seabed parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SeabedParams {
    /// Seed of the Perlin noise (the same seed and parameters give the same seabed).
    pub seed: u32,
    /// Distortion level 0 (flat sand) ..= 12 (chaotic).
    pub distortion: u8,
    /// Mean seabed depth (NED z), m. Default 10 m: 5 m below a vehicle at 5 m depth.
    pub mean_depth: f64,
    /// Noise *Scale*: texture coordinates per metre (Blender's Scale; 0.22 as in the thesis).
    pub scale: f64,
    /// Noise *Detail*: number of fBm octaves (10 as in the thesis).
    pub detail: usize,
    /// Noise *Roughness*: amplitude ratio between octaves (0.5 as in the thesis).
    pub roughness: f64,
    /// Relief amplitude per distortion level, m (a choice of this simulator: 0.15 m gives about
    /// ±1.8 m at level 12).
    pub relief_per_level: f64,
    /// Grid spacing of the ray-cast surface, m.
    pub resolution: f64,
}

impl Default for SeabedParams {
    fn default() -> Self {
        SeabedParams {
            seed: 0,
            distortion: 4,
            mean_depth: 10.0,
            scale: 0.22,
            detail: 10,
            roughness: 0.5,
            relief_per_level: 0.15,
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
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(SimError::new(format!("{field}.scale"), "must be a positive number (texture units per metre)"));
        }
        if self.detail == 0 || self.detail > 16 {
            return Err(SimError::new(format!("{field}.detail"), "must be 1..=16 octaves"));
        }
        if !(self.roughness.is_finite() && self.roughness > 0.0 && self.roughness < 1.0) {
            return Err(SimError::new(format!("{field}.roughness"), "must be in (0, 1)"));
        }
        if !(self.relief_per_level.is_finite() && self.relief_per_level >= 0.0) {
            return Err(SimError::new(format!("{field}.relief_per_level"), "must be finite and >= 0"));
        }
        if !(self.resolution.is_finite() && self.resolution >= 0.01 && self.resolution <= 5.0) {
            return Err(SimError::new(format!("{field}.resolution"), "must be in [0.01, 5] m"));
        }
        Ok(())
    }

    /// A stable identifier of this seabed (runs with the same id crossed the same seabed).
    pub fn id(&self) -> String {
        format!(
            "fbm-seed{}-S{}-D{}-R{}-dist{}-mean{}-relief{}",
            self.seed, self.scale, self.detail, self.roughness, self.distortion, self.mean_depth, self.relief_per_level
        )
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
    height: Fbm<Perlin>,
    warp_x: Fbm<Perlin>,
    warp_y: Fbm<Perlin>,
}

impl NoiseField {
    fn new(params: &SeabedParams) -> Self {
        let s = params.seed;
        let height = Fbm::<Perlin>::new(s)
            .set_octaves(params.detail)
            .set_frequency(1.0)
            .set_lacunarity(2.0)
            .set_persistence(params.roughness);
        let warp = |seed: u32| Fbm::<Perlin>::new(seed).set_octaves(4).set_frequency(1.0).set_lacunarity(2.0).set_persistence(0.5);
        NoiseField {
            params: params.clone(),
            height,
            warp_x: warp(s.wrapping_add(0x9E37_79B9)),
            warp_y: warp(s.wrapping_add(0x7F4A_7C15)),
        }
    }

    fn height(&self, x: f64, y: f64) -> f64 {
        let p = &self.params;
        if p.distortion == 0 || p.relief_per_level == 0.0 {
            return p.mean_depth;
        }
        let d = p.distortion as f64;
        // Offset so that the origin is not a Perlin lattice point (noise is 0 there).
        let qx = p.scale * x + 0.318_309;
        let qy = p.scale * y + 0.577_215;
        let wx = qx + d * self.warp_x.get([qx, qy]);
        let wy = qy + d * self.warp_y.get([qx, qy]);
        p.mean_depth - p.relief_per_level * d * self.height.get([wx, wy])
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
    fn distortion_zero_is_flat() {
        let sb = Seabed::new(&SeabedParams { distortion: 0, ..Default::default() }, area()).unwrap();
        assert!(sb.grid().iter().all(|&z| z == 10.0));
        assert_eq!(sb.roughness(), (0.0, 0.0));
    }

    #[test]
    fn roughness_grows_with_distortion() {
        let mut last = (0.0, 0.0);
        for d in [0u8, 2, 4, 8, 12] {
            let sb = Seabed::new(&SeabedParams { distortion: d, seed: 7, ..Default::default() }, area()).unwrap();
            let r = sb.roughness();
            if d > 0 {
                assert!(r.0 > last.0 && r.1 > last.1, "distortion {d}: roughness {r:?} not above {last:?}");
            }
            last = r;
        }
        assert!(last.0 > 0.3, "level 12 should have decimetre-scale relief, got {last:?}");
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
        let sb = Seabed::new(&SeabedParams { distortion: 0, mean_depth: 12.0, ..Default::default() }, area()).unwrap();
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
