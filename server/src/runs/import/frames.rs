//! Frame conventions (REP-103 / REP-105) and the conversions the importer applies.
//!
//! - ENU world (Gazebo's `world`, x east, y north, z up) pairs with an FLU body (`base_link`:
//!   x forward, y left, z up); NED world (`world_ned`, x north, y east, z down) with an FRD body
//!   (`base_link_ned`). UUV Simulator publishes `world_ned` as `world` rotated by yaw π/2, roll π.
//! - ENU ↔ NED: `W = [[0,1,0],[1,0,0],[0,0,-1]]` (x and y swap, z flips); it is its own inverse.
//! - FLU ↔ FRD: `B = diag(1,-1,-1)` (a rotation by π about x); its own inverse.
//! - attitude: with `R_src` the body → world rotation of the source quaternion,
//!   `R_dst = W · R_src · B` when both frames change, reported as ZYX Euler angles
//!   (`R = Rz(yaw)·Ry(pitch)·Rx(roll)`).

/// A 3×3 matrix, rows.
pub type Mat3 = [[f64; 3]; 3];

/// Identity.
pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
/// ENU ↔ NED world axes.
pub const ENU_NED: Mat3 = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];
/// FLU ↔ FRD body axes.
pub const FLU_FRD: Mat3 = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];

/// The Desistek SAGA's DVL frame (`dvl_link`) → FRD body: the DVL reports surge in its z axis.
/// Checked on the shared bags against `pose_gt`'s velocity (world frame, rotated into the body):
/// surge = `velocity.z` (correlation 0.99), left sway = `velocity.y`, up heave = −`velocity.x`,
/// so in FRD: u = z, v = −y, w = x. This is a proper rotation (det +1): π/2 about y, then π
/// about x.
pub const SAGA_DVL_TO_FRD: Mat3 = [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]];

/// `a · b`.
pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// `a · v`.
pub fn apply(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

/// Whether `a` is a rotation matrix (orthonormal, det +1) to `tol`.
pub fn is_rotation(a: &Mat3, tol: f64) -> bool {
    if a.iter().flatten().any(|x| !x.is_finite()) {
        return false;
    }
    let at = [
        [a[0][0], a[1][0], a[2][0]],
        [a[0][1], a[1][1], a[2][1]],
        [a[0][2], a[1][2], a[2][2]],
    ];
    let p = mul(a, &at);
    let ortho = (0..3).all(|i| (0..3).all(|j| (p[i][j] - if i == j { 1.0 } else { 0.0 }).abs() <= tol));
    let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    ortho && (det - 1.0).abs() <= tol
}

/// Rotation matrix of a unit quaternion `(x, y, z, w)` (normalised here).
pub fn quat_to_matrix(q: [f64; 4]) -> Mat3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// ZYX Euler angles `[roll, pitch, yaw]` of `R = Rz(yaw)·Ry(pitch)·Rx(roll)`.
pub fn euler_zyx(r: &Mat3) -> [f64; 3] {
    let roll = r[2][1].atan2(r[2][2]);
    let pitch = -(r[2][0].clamp(-1.0, 1.0)).asin();
    let yaw = r[1][0].atan2(r[0][0]);
    [roll, pitch, yaw]
}

/// `Rz(yaw)·Ry(pitch)·Rx(roll)`.
pub fn matrix_zyx(rpy: [f64; 3]) -> Mat3 {
    let (sr, cr) = rpy[0].sin_cos();
    let (sp, cp) = rpy[1].sin_cos();
    let (sy, cy) = rpy[2].sin_cos();
    let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
    let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
    let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
    mul(&rz, &mul(&ry, &rx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Mat3, b: &Mat3, tol: f64) -> bool {
        (0..3).all(|i| (0..3).all(|j| (a[i][j] - b[i][j]).abs() <= tol))
    }

    #[test]
    fn conversion_matrices_are_rotations() {
        // ENU↔NED is a proper rotation (π about (1,1,0)/√2), and its own inverse.
        assert!(is_rotation(&ENU_NED, 1e-12));
        assert!(close(&mul(&ENU_NED, &ENU_NED), &IDENTITY, 0.0));
        assert!(close(&mul(&FLU_FRD, &FLU_FRD), &IDENTITY, 0.0));
    }

    #[test]
    fn euler_round_trip_and_quaternion() {
        for rpy in [[0.1, -0.2, 0.3], [-1.0, 0.5, 2.5], [0.0, 0.0, -3.0]] {
            let r = matrix_zyx(rpy);
            let back = euler_zyx(&r);
            for k in 0..3 {
                assert!((back[k] - rpy[k]).abs() < 1e-12, "{rpy:?} -> {back:?}");
            }
            assert!(is_rotation(&r, 1e-12));
        }
        // yaw 90° about z as a quaternion.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let r = quat_to_matrix([0.0, 0.0, h, h]);
        assert!(close(&r, &matrix_zyx([0.0, 0.0, std::f64::consts::FRAC_PI_2]), 1e-12));
    }

    #[test]
    fn level_vehicle_heading_east_in_enu_has_yaw_pi_over_2_in_ned() {
        // Identity attitude in ENU/FLU: x forward = east.
        let r = mul(&ENU_NED, &mul(&IDENTITY, &FLU_FRD));
        let rpy = euler_zyx(&r);
        assert!(rpy[0].abs() < 1e-12 && rpy[1].abs() < 1e-12);
        assert!((rpy[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // A nose-up pitch in FLU (negative rotation about +y left) is a positive NED pitch.
        let nose_up_flu = matrix_zyx([0.0, -0.2, 0.0]);
        let rpy = euler_zyx(&mul(&ENU_NED, &mul(&nose_up_flu, &FLU_FRD)));
        assert!((rpy[1] - 0.2).abs() < 1e-12, "{rpy:?}");
    }

    #[test]
    fn dvl_mapping_is_a_proper_rotation() {
        assert!(is_rotation(&SAGA_DVL_TO_FRD, 1e-12));
        assert!(is_rotation(&FLU_FRD, 1e-12));
        assert_eq!(apply(&SAGA_DVL_TO_FRD, [0.0, 0.0, 1.0]), [1.0, 0.0, 0.0]);
        assert!(
            !is_rotation(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], 1e-9),
            "a reflection is rejected"
        );
    }
}
