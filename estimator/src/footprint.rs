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

/// The default DVL geometry (the simulator's and the Desistek SAGA's in UUV Simulator): Janus,
/// 30° from vertical at azimuths 45°, 135°, 225°, 315°, for range columns `beam0` … `beam3`.
pub fn default_janus() -> [[f64; 3]; 4] {
    janus(30.0, [45.0, 135.0, 225.0, 315.0])
}

/// The vertical (altimeter) beam, body z.
pub const VERTICAL: [f64; 3] = [0.0, 0.0, 1.0];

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
}
