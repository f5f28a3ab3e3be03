//! Where a range beam meets the seabed: the **footprint** of a slant range.
//!
//! A beam with unit direction **b** in the body frame (FRD: x forward, y right, z down), fired
//! from the vehicle at world position **p** (NED) with attitude (roll φ, pitch θ, yaw ψ; ZYX
//! Euler, R = Rz(ψ)·Ry(θ)·Rx(φ), body → world), returning slant range r, hits the seabed at
//!
//! ```text
//! f = p + r · R(φ, θ, ψ) · b
//! ```
//!
//! (sensors at the body origin: lever arms neglected, as the simulator does). The footprint's
//! z is the seabed's NED z (positive down). For the vertical beam b = (0, 0, 1) at zero roll and
//! pitch this is the thesis' `seabed_z = vehicle_z + range` straight under the vehicle.

/// The body → world rotation of a ZYX Euler attitude `[roll, pitch, yaw]` (rad).
pub fn rotation(attitude: [f64; 3]) -> [[f64; 3]; 3] {
    let (sr, cr) = attitude[0].sin_cos();
    let (sp, cp) = attitude[1].sin_cos();
    let (sy, cy) = attitude[2].sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// The world direction of body direction `b` at `attitude`.
pub fn world_direction(attitude: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let r = rotation(attitude);
    [0, 1, 2].map(|i| r[i][0] * b[0] + r[i][1] * b[1] + r[i][2] * b[2])
}

/// The seabed point of a slant `range` along body direction `b` from `position` at `attitude`.
pub fn footprint(position: [f64; 3], attitude: [f64; 3], b: [f64; 3], range: f64) -> [f64; 3] {
    let d = world_direction(attitude, b);
    [0, 1, 2].map(|i| position[i] + range * d[i])
}

/// A Janus DVL's four beams, `angle_deg` from body z at azimuths `azimuths_deg` from body x
/// towards body y (FRD), as unit vectors.
pub fn janus(angle_deg: f64, azimuths_deg: [f64; 4]) -> [[f64; 3]; 4] {
    let (sa, ca) = angle_deg.to_radians().sin_cos();
    azimuths_deg.map(|az| {
        let (s, c) = az.to_radians().sin_cos();
        [sa * c, sa * s, ca]
    })
}

/// The default DVL geometry (the simulator's, and the fallback for runs that name their range
/// columns `beam0` … `beam3` without `beam_directions`): Janus, 30° from vertical at azimuths
/// 45°, 135°, 225°, 315°. (The Desistek SAGA of UUV Simulator is not this: its DVL macro mounts
/// the sonars in a "+" pattern, see `server/profiles/desistek_saga.toml`.)
pub fn default_janus() -> [[f64; 3]; 4] {
    janus(30.0, [45.0, 135.0, 225.0, 315.0])
}

/// The vertical (altimeter) beam, body z.
pub const VERTICAL: [f64; 3] = [0.0, 0.0, 1.0];

/// How well two beams' soundings agree where beam `b`'s footprints fall on beam `a`'s footprint
/// track: `a`'s consecutive footprints (in order) are joined by segments no longer than
/// `max_gap` (m); each footprint of `b` whose horizontal position projects onto a segment within
/// `max_offset` (m) of it is compared with the segment's elevation interpolated there. Returns
/// the robust standard deviation (1.4826 · median absolute deviation) of those elevation
/// differences and how many there were; `None` below 10. Non-finite footprints are skipped.
///
/// On a recording whose beams trace one line (a DVL's fore and aft beams on a straight run) this
/// checks the mounting geometry: with the right directions the difference is the range noise and
/// the interpolation error, with wrong ones the beams are compared at different seabed points.
pub fn track_agreement(a: &[[f64; 3]], b: &[[f64; 3]], max_offset: f64, max_gap: f64) -> Option<(f64, usize)> {
    use std::collections::HashMap;
    let cell = max_gap.max(max_offset).max(1e-6);
    let key = |x: f64, y: f64| ((x / cell).floor() as i64, (y / cell).floor() as i64);
    let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    let mut cells: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for s in 0..a.len().saturating_sub(1) {
        let (p0, p1) = (&a[s], &a[s + 1]);
        if !(finite(p0) && finite(p1)) || ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt() > max_gap {
            continue;
        }
        let (k0, k1) = (key(p0[0].min(p1[0]), p0[1].min(p1[1])), key(p0[0].max(p1[0]), p0[1].max(p1[1])));
        for i in k0.0..=k1.0 {
            for j in k0.1..=k1.1 {
                cells.entry((i, j)).or_default().push(s);
            }
        }
    }
    let mut d = Vec::new();
    for q in b.iter().filter(|q| finite(q)) {
        let (ci, cj) = key(q[0], q[1]);
        let mut best: Option<(f64, f64)> = None;
        for i in ci - 1..=ci + 1 {
            for j in cj - 1..=cj + 1 {
                for &s in cells.get(&(i, j)).into_iter().flatten() {
                    let (p0, p1) = (&a[s], &a[s + 1]);
                    let (ex, ey) = (p1[0] - p0[0], p1[1] - p0[1]);
                    let l2 = ex * ex + ey * ey;
                    if l2 <= 0.0 {
                        continue;
                    }
                    let w = ((q[0] - p0[0]) * ex + (q[1] - p0[1]) * ey) / l2;
                    if !(0.0..=1.0).contains(&w) {
                        continue;
                    }
                    let off = ((q[0] - p0[0] - w * ex).powi(2) + (q[1] - p0[1] - w * ey).powi(2)).sqrt();
                    if off <= max_offset && best.is_none_or(|(o, _)| off < o) {
                        best = Some((off, q[2] - ((1.0 - w) * p0[2] + w * p1[2])));
                    }
                }
            }
        }
        if let Some((_, dz)) = best {
            d.push(dz);
        }
    }
    if d.len() < 10 {
        return None;
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let m = median(&mut d);
    let mut dev: Vec<f64> = d.iter().map(|x| (x - m).abs()).collect();
    Some((1.4826 * median(&mut dev), d.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn near(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn vertical_beam_level_vehicle_is_straight_down() {
        let f = footprint([10.0, -4.0, 5.0], [0.0, 0.0, 1.3], VERTICAL, 12.0);
        assert!(near(f, [10.0, -4.0, 17.0], 1e-12), "{f:?}");
    }

    #[test]
    fn janus_beam_hand_computed() {
        // Beam 0: 30° from vertical towards 45° (forward-right). Level vehicle heading north:
        // horizontal reach r·sin 30° split equally north and east, depth r·cos 30°.
        let b = default_janus()[0];
        let r = 10.0;
        let f = footprint([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], b, r);
        let h = r * 0.5 / 2f64.sqrt();
        assert!(near(f, [h, h, 2.0 + r * 3f64.sqrt() / 2.0], 1e-12), "{f:?}");
        // Heading east (yaw 90°): forward is east, right is south.
        let f = footprint([0.0, 0.0, 0.0], [0.0, 0.0, std::f64::consts::FRAC_PI_2], b, r);
        assert!(near(f, [-h, h, r * 3f64.sqrt() / 2.0], 1e-12), "{f:?}");
    }

    #[test]
    fn pitch_and_roll_tilt_the_vertical_beam() {
        // Nose up by θ (positive pitch in FRD/NED): the belly turns forward, so the down beam
        // swings ahead: f = p + r(sin θ, 0, cos θ).
        let th = 0.2f64;
        let f = footprint([0.0; 3], [0.0, th, 0.0], VERTICAL, 5.0);
        assert!(near(f, [5.0 * th.sin(), 0.0, 5.0 * th.cos()], 1e-12), "{f:?}");
        // Right side down by φ: body z tilts to the left (−y): f = p + r(0, −sin φ, cos φ).
        let ph = 0.3f64;
        let f = footprint([0.0; 3], [ph, 0.0, 0.0], VERTICAL, 5.0);
        assert!(near(f, [0.0, -5.0 * ph.sin(), 5.0 * ph.cos()], 1e-12), "{f:?}");
    }

    #[test]
    fn rotation_is_orthonormal() {
        let r = rotation([0.3, -0.7, 2.1]);
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    /// Two beams over a sloped, rippled seabed: the same surface gives agreement at the noise
    /// (σ·√(1 + (1−w)² + w²) ≈ 1.2σ on average), a track beside the other gives none, and an
    /// elevation error in one beam shows in full.
    #[test]
    fn track_agreement_measures_the_beams_disagreement() {
        use rand::{Rng, SeedableRng};
        let seabed = |x: f64, y: f64| 20.0 + 0.1 * x + 0.3 * (0.7 * x).sin() + 0.05 * y;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut gauss = || {
            let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let track = |x0: f64, y: f64, sigma: f64, g: &mut dyn FnMut() -> f64| -> Vec<[f64; 3]> {
            (0..400).map(|k| {
                let x = x0 + 0.15 * k as f64;
                [x, y, seabed(x, y) + sigma * g()]
            }).collect()
        };
        let a = track(0.0, 1.0, 0.0, &mut gauss);
        let b = track(0.07, 1.0, 0.0, &mut gauss);
        let (s, n) = track_agreement(&a, &b, 0.25, 0.5).unwrap();
        assert!(n > 390 && s < 2e-3, "noise-free: {s} from {n}");
        let (a, b) = (track(0.0, 1.0, 0.1, &mut gauss), track(0.07, 1.0, 0.1, &mut gauss));
        let (s, _) = track_agreement(&a, &b, 0.25, 0.5).unwrap();
        assert!((0.09..0.15).contains(&s), "σ = 0.1 on both: {s}");
        assert!(track_agreement(&a, &track(0.0, 2.0, 0.0, &mut gauss), 0.25, 0.5).is_none(), "a track 1 m aside never matches");
        let shifted: Vec<[f64; 3]> = b.iter().map(|p| [p[0], p[1], p[2] + if p[0] > 30.0 { 0.5 } else { -0.5 }]).collect();
        let (s, _) = track_agreement(&a, &shifted, 0.25, 0.5).unwrap();
        assert!(s > 0.3, "a half-metre disagreement shows: {s}");
    }
}
