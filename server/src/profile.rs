//! The reconstructed seabed profile along a run's track, its seabed grid
//! ([`estimator::grid::grid`], Gaussian-weighted like MB-System's default) and the grid's PNG.
//!
//! Sign convention: NED, z positive **down**. `vehicle_z` is the vehicle's depth (depth sensor,
//! else the measured state's z), the beam is taken as vertical, and the seabed's z is
//! `seabed_z = vehicle_z + range` (a deeper seabed has a larger z), exactly as
//! [`BuiltProblem::seabed_z`] and the client demo compute it. Its standard deviation is the
//! depth row's posterior standard deviation (`predicted_std` / `smoothed_std`): the offset and
//! the vehicle depth are taken as exact. The grid is made of the soundings of a
//! [`SoundingSet`]: by default every beam at its seabed footprint (NED z, down, as the profile's),
//! the profile's vertical seabed z only for `vertical`.

use estimator::grid::{GridSpec, SeabedGrid, Sounding};
use faer::Mat;
use serde::Serialize;
use serde_json::Value;

use crate::runs::problem::{BuiltProblem, OutputRow};

/// The seabed profile of a solved run problem (all vectors n_T long; NaN → JSON null).
#[derive(Clone, Debug, Serialize)]
pub struct SeabedProfile {
    /// The sign convention, in words.
    pub convention: &'static str,
    /// `"reconstruction"` (the x/y rows' smoothed reconstruction) or `"dead_reckoned"`.
    pub position_source: &'static str,
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Vehicle depth, m (NED z, down).
    pub vehicle_z: Vec<f64>,
    /// Range from the nominal reconstruction (`predicted` + depth offset), m.
    pub range_predicted: Vec<f64>,
    /// Range from the smoothed reconstruction (`smoothed` + depth offset), m.
    pub range_smoothed: Vec<f64>,
    /// Seabed z = vehicle_z + range_predicted (NED, down), m.
    pub seabed_z_predicted: Vec<f64>,
    /// Seabed z = vehicle_z + range_smoothed (NED, down), m.
    pub seabed_z_smoothed: Vec<f64>,
    /// Standard deviation of `seabed_z_predicted` (from `predicted_std`; null without posterior).
    pub seabed_z_predicted_std: Option<Vec<f64>>,
    /// Standard deviation of `seabed_z_smoothed` (from `smoothed_std`; null without posterior).
    pub seabed_z_smoothed_std: Option<Vec<f64>>,
    /// Seabed z of the measurement: [`BuiltProblem::seabed_z`] of the measured range (the
    /// sonar-SLAM input's `ranges`, after the builder's range flags), null where it has none.
    pub seabed_z_measured: Vec<f64>,
    /// Seabed z of the ground truth's noise-free range, when the run carries one (else null).
    pub seabed_z_truth: Option<Vec<f64>>,
}

pub const CONVENTION: &str = "NED, z positive down: seabed_z = vehicle_z + range (vertical beam); grid elevation = seabed_z";

/// The solved reconstruction over the problem's first n_T steps (n_T × n_y each).
pub struct Reconstruction<'a> {
    pub predicted: &'a Mat<f64>,
    pub smoothed: &'a Mat<f64>,
    pub predicted_std: Option<&'a Mat<f64>>,
    pub smoothed_std: Option<&'a Mat<f64>>,
}

/// The profile, or `None` when the problem has no depth row.
pub fn seabed_profile(built: &BuiltProblem, rec: &Reconstruction) -> Option<SeabedProfile> {
    let col = |r: OutputRow| built.rows.iter().position(|x| *x == r);
    let d = col(OutputRow::Depth)?;
    built.depth_offset?;
    let n_t = rec.predicted.nrows().min(built.times.len());
    let (cx, cy) = (col(OutputRow::X), col(OutputRow::Y));
    let pick = |m: &Mat<f64>, k: usize, c: usize| if k < m.nrows() && c < m.ncols() { m[(k, c)] } else { f64::NAN };
    let rec_xy = |k: usize, c: usize| {
        let s = pick(rec.smoothed, k, c);
        if s.is_finite() { s } else { pick(rec.predicted, k, c) }
    };
    let mut p = SeabedProfile {
        convention: CONVENTION,
        position_source: if cx.is_some() && cy.is_some() { "reconstruction" } else { "dead_reckoned" },
        t: built.times[..n_t].to_vec(),
        x: vec![],
        y: vec![],
        vehicle_z: vec![],
        range_predicted: vec![],
        range_smoothed: vec![],
        seabed_z_predicted: vec![],
        seabed_z_smoothed: vec![],
        seabed_z_predicted_std: rec.predicted_std.map(|m| (0..n_t).map(|k| pick(m, k, d)).collect()),
        seabed_z_smoothed_std: rec.smoothed_std.map(|m| (0..n_t).map(|k| pick(m, k, d)).collect()),
        seabed_z_measured: vec![],
        seabed_z_truth: None,
    };
    for k in 0..n_t {
        p.x.push(match cx {
            Some(c) => rec_xy(k, c),
            None => built.dead_reckoned[(k, 0)],
        });
        p.y.push(match cy {
            Some(c) => rec_xy(k, c),
            None => built.dead_reckoned[(k, 1)],
        });
        let vz = built.seabed_z(k, 0.0).zip(built.to_range(0.0)).map(|(z, r)| z - r).unwrap_or(f64::NAN);
        p.vehicle_z.push(vz);
        let (dp, ds) = (pick(rec.predicted, k, d), pick(rec.smoothed, k, d));
        p.range_predicted.push(built.to_range(dp).unwrap_or(f64::NAN));
        p.range_smoothed.push(built.to_range(ds).unwrap_or(f64::NAN));
        p.seabed_z_predicted.push(built.seabed_z(k, dp).unwrap_or(f64::NAN));
        p.seabed_z_smoothed.push(built.seabed_z(k, ds).unwrap_or(f64::NAN));
    }
    let (measured, truth) = measured_and_truth(built, n_t);
    p.seabed_z_measured = measured;
    p.seabed_z_truth = truth;
    Some(p)
}

/// The measurement and the truth on the profile's axis (ranges, not offset, mapped through
/// [`BuiltProblem::seabed_z`] like the reconstruction), for drawing beside it. Read from the
/// navigation block and the ground truth, not from the problem's rows (the two-stage variant's
/// first stage has no depth row).
fn measured_and_truth(built: &BuiltProblem, n_t: usize) -> (Vec<f64>, Option<Vec<f64>>) {
    let on_axis = |k: usize, range: Option<&f64>| match (range, built.depth_offset) {
        (Some(r), Some(o)) if r.is_finite() => built.seabed_z(k, r - o).unwrap_or(f64::NAN),
        _ => f64::NAN,
    };
    let measured = (0..n_t).map(|k| on_axis(k, built.navigation.ranges.get(k))).collect();
    let truth = built
        .ground_truth
        .as_ref()
        .filter(|g| g.range.iter().take(n_t).any(|r| r.is_finite()))
        .map(|g| (0..n_t).map(|k| on_axis(k, g.range.get(k))).collect());
    (measured, truth)
}

impl SeabedProfile {
    /// The soundings to grid: the smoothed seabed z (the nominal one where it is missing) at
    /// the estimated positions, σ from the matching posterior std (0 when unknown).
    pub fn soundings(&self) -> Vec<Sounding> {
        (0..self.t.len())
            .map(|k| {
                let (z, sd) = if self.seabed_z_smoothed[k].is_finite() {
                    (self.seabed_z_smoothed[k], self.seabed_z_smoothed_std.as_ref().map(|s| s[k]))
                } else {
                    (self.seabed_z_predicted[k], self.seabed_z_predicted_std.as_ref().map(|s| s[k]))
                };
                let sigma = sd.filter(|s| s.is_finite() && *s >= 0.0).unwrap_or(0.0);
                Sounding { x: self.x[k], y: self.y[k], z, sigma }
            })
            .collect()
    }

    /// Grid the soundings.
    pub fn grid(&self, spec: &GridSpec) -> Result<SeabedGrid, estimator::grid::GridError> {
        estimator::grid::grid(&self.soundings(), spec)
    }
}

fn colour(t: f64) -> [u8; 3] {
    // A viridis-like ramp (dark blue → green → yellow); t in [0, 1].
    const STOPS: [[f64; 3]; 5] = [[68.0, 1.0, 84.0], [59.0, 82.0, 139.0], [33.0, 145.0, 140.0], [94.0, 201.0, 98.0], [253.0, 231.0, 37.0]];
    let t = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f64;
    let mut c = [0u8; 3];
    for (ch, v) in c.iter_mut().enumerate() {
        *v = (STOPS[i][ch] + f * (STOPS[i + 1][ch] - STOPS[i][ch])).round() as u8;
    }
    c
}

/// The grid of a result document (`results.grid`: nx, ny, elevation with nulls) as an RGBA PNG
/// of nx × ny pixels, one pixel per cell, x to the right; image row 0 is the cell row
/// with the largest y; colour-mapped elevation (shallow dark, deep yellow), empty cells
/// transparent.
pub fn grid_png(grid: &Value) -> Result<Vec<u8>, String> {
    let g = SeabedGrid::from_json(grid).map_err(|e| e.to_string())?;
    let (nx, ny, elev) = (g.nx, g.ny, &g.elevation);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in elev.iter().filter(|v| v.is_finite()) {
        lo = lo.min(*v);
        hi = hi.max(*v);
    }
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut data = Vec::with_capacity(nx * ny * 4);
    for r in 0..ny {
        let j = ny - 1 - r;
        for i in 0..nx {
            let v = elev[j * nx + i];
            if v.is_finite() {
                let c = colour((v - lo) / span);
                data.extend_from_slice(&[c[0], c[1], c[2], 255]);
            } else {
                data.extend_from_slice(&[0, 0, 0, 0]);
            }
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, nx as u32, ny as u32);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(&data).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Which soundings a grid is made of (`grid.soundings` of the execute request). The default,
/// `all`, is the most accurate set `sdpgd survey` measures (docs/survey.md).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SoundingSet {
    /// The default: the SDP-GD reconstruction of the depth beam at its footprint, and every
    /// other beam's measured range at its footprint.
    #[default]
    All,
    /// The depth beam's SDP-GD reconstruction at its footprint only.
    Estimated,
    /// Every beam's measured range at its footprint (the raw soundings).
    Measured,
    /// The thesis' profile: the depth beam's reconstruction straight under the vehicle, the beam
    /// taken as vertical ([`SeabedProfile::soundings`]); for runs without attitude, whose
    /// footprints cannot be placed. Biased deep by r·(1 − cos α) for a beam α off vertical.
    Vertical,
}

/// The body-frame direction of each `ranges` column of `run`: its `beam_directions`, else by
/// column name (`beam0` … `beam3`: the default Janus DVL, `altimeter`: body z), in the run's
/// body frame (FRD for NED, FLU for ENU: y and z negated); `None` for a column without one.
pub fn beam_directions(run: &crate::runs::Run) -> Vec<Option<[f64; 3]>> {
    let Some(r) = &run.ranges else { return vec![] };
    if let Some(b) = &run.beam_directions {
        return b.iter().map(|d| Some(*d)).collect();
    }
    let janus = estimator::footprint::default_janus();
    let frd_to_run = |d: [f64; 3]| if run.frame == crate::runs::Frame::Ned { d } else { [d[0], -d[1], -d[2]] };
    r.columns
        .iter()
        .map(|c| match c.as_str() {
            "altimeter" => Some(frd_to_run(estimator::footprint::VERTICAL)),
            c => c.strip_prefix("beam").and_then(|i| i.parse::<usize>().ok()).filter(|i| *i < 4).map(|i| frd_to_run(janus[i])),
        })
        .collect()
}

/// Column `c` of `ranges` at `times`: the sample at the same time (±1 µs), else linear between
/// the two neighbouring valid samples when they are at most `MAX_GAP_S` apart; NaN otherwise
/// and for invalid ranges (≤ 0 or above `max_range`).
fn column_at(ranges: &crate::runs::Stream, c: usize, times: &[f64], max_range: f64) -> Vec<f64> {
    const MAX_GAP_S: f64 = 1.0;
    let mut v = ranges.column(c);
    estimator::preprocess::flag_ranges(&mut v, max_range);
    times
        .iter()
        .map(|&t| {
            let i = ranges.t.partition_point(|s| *s < t - 1e-6);
            if i < ranges.t.len() && (ranges.t[i] - t).abs() <= 1e-6 {
                return v[i];
            }
            if i == 0 || i >= ranges.t.len() {
                return f64::NAN;
            }
            let (t0, t1) = (ranges.t[i - 1], ranges.t[i]);
            if t1 - t0 > MAX_GAP_S {
                return f64::NAN;
            }
            v[i - 1] + (v[i] - v[i - 1]) * (t - t0) / (t1 - t0)
        })
        .collect()
}

impl SeabedProfile {
    /// The soundings of `set`: each beam's range at its seabed footprint
    /// ([`estimator::footprint::footprint`]: vehicle position (x, y from the profile, z the
    /// vehicle depth), attitude at the sample time, the beam's body direction), σ of the
    /// footprint's z = σ_range · |d_z| (d the beam's world direction). The depth beam
    /// (`range_beam`) carries the reconstruction and its posterior std; the others the measured
    /// range and the depth beam's measured noise std (`depth_noise_std`, 0 when unknown).
    /// Samples without an attitude give no sounding; a run without any is an error (its
    /// footprints cannot be placed: ask for `vertical`).
    pub fn beam_soundings(&self, built: &BuiltProblem, run: &crate::runs::Run, set: SoundingSet) -> Result<Vec<Sounding>, String> {
        if set == SoundingSet::Vertical {
            return Ok(self.soundings());
        }
        if !built.attitude.iter().any(|a| a.iter().all(|v| v.is_finite())) {
            return Err("grid.soundings: the beams' footprints need the run's attitude, and it has none in the window; use \"vertical\" (the beam taken as vertical under the vehicle)".into());
        }
        let Some(ranges) = &run.ranges else { return Ok(vec![]) };
        let dirs = beam_directions(run);
        let depth_beam = built.spec.range_beam;
        let noise = built.depth_noise_std.filter(|s| s.is_finite() && *s >= 0.0).unwrap_or(0.0);
        let n_t = self.t.len();
        let mut out = Vec::new();
        for (c, dir) in dirs.iter().enumerate() {
            let Some(b) = dir else { continue };
            let estimated = c == depth_beam && set != SoundingSet::Measured;
            if !estimated && set == SoundingSet::Estimated {
                continue;
            }
            let (range, sigma): (Vec<f64>, Vec<f64>) = if estimated {
                let std = self.seabed_z_smoothed_std.as_ref().or(self.seabed_z_predicted_std.as_ref());
                (0..n_t)
                    .map(|k| {
                        let r = if self.range_smoothed[k].is_finite() { self.range_smoothed[k] } else { self.range_predicted[k] };
                        (r, std.map(|s| s[k]).filter(|s| s.is_finite() && *s >= 0.0).unwrap_or(0.0))
                    })
                    .unzip()
            } else {
                (column_at(ranges, c, &self.t, built.spec.max_range_m), vec![noise; n_t])
            };
            for k in 0..n_t {
                let att = built.attitude.get(k).copied().unwrap_or([f64::NAN; 3]);
                let p = [self.x[k], self.y[k], self.vehicle_z[k]];
                let f = estimator::footprint::footprint(p, att, *b, range[k]);
                let dz = estimator::footprint::world_direction(att, *b)[2].abs();
                out.push(Sounding { x: f[0], y: f[1], z: f[2], sigma: sigma[k] * dz });
            }
        }
        Ok(out)
    }
}
