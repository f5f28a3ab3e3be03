//! A Desistek-SAGA-like ROV: 6-DOF Fossen model, three thrusters, velocity PID controller.
//!
//! State: η = [x, y, z, φ, θ, ψ] (NED position, m; ZYX Euler angles, rad) and
//! ν = [u, v, w, p, q, r] (FRD body velocity over ground, m/s and rad/s). With the relative
//! velocity ν_r = ν − [Rᵀ v_c; 0] in a current v_c (world frame), the model is (Fossen 2011, eq.
//! 7.190 with an irrotational current whose rate of change is neglected):
//!
//! ```text
//! η̇ = J(η) ν
//! (M_RB + M_A) ν̇ + C_RB(ν) ν + C_A(ν_r) ν_r + (D_lin + D_quad(|ν_r|)) ν_r + g(η) = τ
//! ```
//!
//! with diagonal M_A, D_lin, D_quad, the centre of gravity at the body origin and the centre of
//! buoyancy `cob_z` above it (metacentric roll/pitch restoring), weight W = m·g and buoyancy B
//! (slightly positive net buoyancy, so the vertical thruster works to hold depth).
//!
//! Thrusters (as in the UUV Simulator's Desistek SAGA, thesis bags' README): 0 port and 1
//! starboard, horizontal, pushing along body x at y = ∓`lever_arm`; 2 vertical, pushing along
//! body z. Thrust T = k_T·|n|·n of the command n, which saturates at ±1414.2. Sway only by
//! turning: there is no lateral thruster.
//!
//! **Parameter sources.** The SAGA datasheet gives a mass of about 10 kg, a 3-thruster layout
//! (two horizontal, one vertical) and a top speed of about 2 knots; the command limit ±1414.2 is
//! measured in the thesis' bags. Inertia, added mass, damping, the thrust coefficient, the lever
//! arm and the buoyancy margin are **guesses** of the right order for a 0.5 m, 10 kg ROV, chosen
//! so that 1 m/s needs about 75 % of the horizontal thrust (as in the bags, whose horizontal
//! commands run near saturation).

use serde::{Deserialize, Serialize};

use super::SimError;

/// Gravity, m/s².
pub const GRAVITY: f64 = 9.81;

/// Vehicle parameters (SI units).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Mass m, kg (datasheet: ≈10 kg).
    pub mass: f64,
    /// Moments of inertia [I_xx, I_yy, I_zz], kg·m² (guess).
    pub inertia: [f64; 3],
    /// Added mass magnitudes [X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ] (kg, kg·m²; guess, enter as −X_u̇ …).
    pub added_mass: [f64; 6],
    /// Linear damping magnitudes [X_u, Y_v, Z_w, K_p, M_q, N_r] (N·s/m, N·m·s; guess).
    pub linear_damping: [f64; 6],
    /// Quadratic damping magnitudes [X_|u|u, …, N_|r|r] (N·s²/m², N·m·s²; guess).
    pub quadratic_damping: [f64; 6],
    /// Buoyancy B, N (guess: W + 2 N, slightly positive).
    pub buoyancy: f64,
    /// Height of the centre of buoyancy above the centre of gravity, m (guess).
    pub cob_height: f64,
    /// Thrust coefficient k_T in T = k_T·|n|·n, N per command² (guess: 20 N at saturation).
    pub thrust_coefficient: f64,
    /// Command saturation |n| ≤ this (thesis bags: 1414.2).
    pub command_limit: f64,
    /// Distance of each horizontal thruster from the centre line, m (guess).
    pub lever_arm: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        let mass = 10.0;
        VehicleParams {
            mass,
            inertia: [0.15, 0.25, 0.30],
            added_mass: [3.0, 8.0, 10.0, 0.05, 0.10, 0.10],
            linear_damping: [5.0, 10.0, 12.0, 0.5, 0.8, 0.8],
            quadratic_damping: [25.0, 40.0, 45.0, 0.2, 0.4, 1.0],
            buoyancy: mass * GRAVITY + 2.0,
            cob_height: 0.03,
            thrust_coefficient: 1.0e-5,
            command_limit: 1414.2,
            lever_arm: 0.15,
        }
    }
}

impl VehicleParams {
    /// Check the fields.
    pub fn validate(&self, field: &str) -> Result<(), SimError> {
        let pos = |name: &str, v: f64| -> Result<(), SimError> {
            if v.is_finite() && v > 0.0 { Ok(()) } else { Err(SimError::new(format!("{field}.{name}"), "must be a positive number")) }
        };
        let nonneg = |name: &str, v: &[f64]| -> Result<(), SimError> {
            match v.iter().position(|x| !(x.is_finite() && *x >= 0.0)) {
                None => Ok(()),
                Some(i) => Err(SimError::new(format!("{field}.{name}[{i}]"), "must be finite and >= 0")),
            }
        };
        pos("mass", self.mass)?;
        for (i, v) in self.inertia.iter().enumerate() {
            pos(&format!("inertia[{i}]"), *v)?;
        }
        nonneg("added_mass", &self.added_mass)?;
        nonneg("linear_damping", &self.linear_damping)?;
        nonneg("quadratic_damping", &self.quadratic_damping)?;
        pos("buoyancy", self.buoyancy)?;
        if !self.cob_height.is_finite() {
            return Err(SimError::new(format!("{field}.cob_height"), "must be finite"));
        }
        pos("thrust_coefficient", self.thrust_coefficient)?;
        pos("command_limit", self.command_limit)?;
        pos("lever_arm", self.lever_arm)?;
        Ok(())
    }

    /// Thrust of one thruster, N, for command `n` (after saturation).
    pub fn thrust(&self, n: f64) -> f64 {
        let n = n.clamp(-self.command_limit, self.command_limit);
        self.thrust_coefficient * n.abs() * n
    }

    /// The command that gives `thrust` N, saturated.
    pub fn command_for(&self, thrust: f64) -> f64 {
        (thrust.signum() * (thrust.abs() / self.thrust_coefficient).sqrt()).clamp(-self.command_limit, self.command_limit)
    }

    /// Largest thrust of one thruster, N.
    pub fn max_thrust(&self) -> f64 {
        self.thrust(self.command_limit)
    }

    /// Generalised force τ = [X, Y, Z, K, M, N] of thruster commands `n` = [port, starboard, vertical].
    pub fn tau(&self, n: [f64; 3]) -> [f64; 6] {
        let (t0, t1, t2) = (self.thrust(n[0]), self.thrust(n[1]), self.thrust(n[2]));
        // Port at y = −l, starboard at y = +l, both along +x: N = (r × F)_z = −y·F_x.
        [t0 + t1, 0.0, t2, 0.0, 0.0, self.lever_arm * (t0 - t1)]
    }
}

/// Rigid-body state (η, ν).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    /// [x, y, z, φ, θ, ψ].
    pub eta: [f64; 6],
    /// [u, v, w, p, q, r].
    pub nu: [f64; 6],
}

/// Body → world rotation R(φ, θ, ψ) = Rz(ψ)·Ry(θ)·Rx(φ), rows.
pub fn rotation(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (sf, cf) = roll.sin_cos();
    let (st, ct) = pitch.sin_cos();
    let (sp, cp) = yaw.sin_cos();
    [
        [cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st],
        [sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf],
        [-st, ct * sf, ct * cf],
    ]
}

/// R·v.
pub fn rotate(r: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// Rᵀ·v.
pub fn rotate_t(r: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Time derivative of the state for thrust `tau` and world current `current`.
pub fn derivative(p: &VehicleParams, s: &VehicleState, tau: &[f64; 6], current: [f64; 3]) -> VehicleState {
    let [_, _, _, phi, theta, psi] = s.eta;
    let nu = s.nu;
    let r = rotation(phi, theta, psi);
    let v1 = [nu[0], nu[1], nu[2]];
    let v2 = [nu[3], nu[4], nu[5]];
    // Kinematics.
    let pos_dot = rotate(&r, v1);
    let (sf, cf) = phi.sin_cos();
    let (ct, tt) = (theta.cos(), theta.tan());
    let ang_dot = [v2[0] + sf * tt * v2[1] + cf * tt * v2[2], cf * v2[1] - sf * v2[2], (sf * v2[1] + cf * v2[2]) / ct];
    // Relative velocity.
    let c_body = rotate_t(&r, current);
    let vr1 = [v1[0] - c_body[0], v1[1] - c_body[1], v1[2] - c_body[2]];
    let nur = [vr1[0], vr1[1], vr1[2], v2[0], v2[1], v2[2]];
    // Rigid-body Coriolis (CG at origin): [m ν₂×ν₁ ; ν₂×(I ν₂)].
    let m = p.mass;
    let i_v2 = [p.inertia[0] * v2[0], p.inertia[1] * v2[1], p.inertia[2] * v2[2]];
    let crb_f = cross(v2, v1).map(|x| m * x);
    let crb_m = cross(v2, i_v2);
    // Added-mass Coriolis: force ν₂ × a₁, moment ν_r1 × a₁ + ν₂ × a₂ with a = M_A ν_r.
    let a1 = [p.added_mass[0] * vr1[0], p.added_mass[1] * vr1[1], p.added_mass[2] * vr1[2]];
    let a2 = [p.added_mass[3] * v2[0], p.added_mass[4] * v2[1], p.added_mass[5] * v2[2]];
    let ca_f = cross(v2, a1);
    let ca_m1 = cross(vr1, a1);
    let ca_m2 = cross(v2, a2);
    // Restoring forces (Fossen eq. 4.6, z_g = 0, z_b = −cob_height).
    let w = m * GRAVITY;
    let b = p.buoyancy;
    let zb = -p.cob_height;
    let st = theta.sin();
    let g = [
        (w - b) * st,
        -(w - b) * ct * sf,
        -(w - b) * ct * cf,
        -zb * b * ct * sf,
        -zb * b * st,
        0.0,
    ];
    let mut nu_dot = [0.0; 6];
    for i in 0..6 {
        let coriolis = if i < 3 { crb_f[i] + ca_f[i] } else { crb_m[i - 3] + ca_m1[i - 3] + ca_m2[i - 3] };
        let damping = (p.linear_damping[i] + p.quadratic_damping[i] * nur[i].abs()) * nur[i];
        let mass = if i < 3 { m + p.added_mass[i] } else { p.inertia[i - 3] + p.added_mass[i] };
        nu_dot[i] = (tau[i] - coriolis - damping - g[i]) / mass;
    }
    VehicleState {
        eta: [pos_dot[0], pos_dot[1], pos_dot[2], ang_dot[0], ang_dot[1], ang_dot[2]],
        nu: nu_dot,
    }
}

fn axpy(s: &VehicleState, h: f64, d: &VehicleState) -> VehicleState {
    let mut out = *s;
    for i in 0..6 {
        out.eta[i] += h * d.eta[i];
        out.nu[i] += h * d.nu[i];
    }
    out
}

/// One classical Runge–Kutta 4 step of `dt` seconds with `tau` and `current` held constant.
pub fn rk4_step(p: &VehicleParams, s: &VehicleState, tau: &[f64; 6], current: [f64; 3], dt: f64) -> VehicleState {
    let k1 = derivative(p, s, tau, current);
    let k2 = derivative(p, &axpy(s, 0.5 * dt, &k1), tau, current);
    let k3 = derivative(p, &axpy(s, 0.5 * dt, &k2), tau, current);
    let k4 = derivative(p, &axpy(s, dt, &k3), tau, current);
    let mut out = *s;
    for i in 0..6 {
        out.eta[i] += dt / 6.0 * (k1.eta[i] + 2.0 * k2.eta[i] + 2.0 * k3.eta[i] + k4.eta[i]);
        out.nu[i] += dt / 6.0 * (k1.nu[i] + 2.0 * k2.nu[i] + 2.0 * k3.nu[i] + k4.nu[i]);
    }
    out.eta[5] = wrap_angle(out.eta[5]);
    out
}

/// Angle wrapped to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut x = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if x <= -std::f64::consts::PI {
        x += two_pi;
    }
    x
}

/// Velocity command: what the mission asks of the velocity controller (the thesis' reference
/// input, `cmd_vel`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VelocityCommand {
    /// Surge speed u, m/s.
    pub surge: f64,
    /// Heave speed w, m/s (positive down).
    pub heave: f64,
    /// Yaw rate r, rad/s.
    pub yaw_rate: f64,
}

/// PID gains of one channel.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
}

/// Velocity controller settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerParams {
    /// Surge channel (N per m/s).
    pub surge: PidGains,
    /// Heave channel (N per m/s).
    pub heave: PidGains,
    /// Yaw-rate channel (N·m per rad/s).
    pub yaw_rate: PidGains,
    /// Model feed-forward of damping and net buoyancy (on in the default).
    pub feed_forward: bool,
    /// Controller rate, Hz (the bags' thruster commands: 20 Hz).
    pub rate_hz: f64,
}

impl Default for ControllerParams {
    fn default() -> Self {
        ControllerParams {
            surge: PidGains { kp: 60.0, ki: 20.0, kd: 0.0 },
            heave: PidGains { kp: 60.0, ki: 20.0, kd: 0.0 },
            yaw_rate: PidGains { kp: 3.0, ki: 1.0, kd: 0.0 },
            feed_forward: true,
            rate_hz: 20.0,
        }
    }
}

/// Velocity PID controller with conditional-integration anti-windup.
#[derive(Clone, Debug)]
pub struct VelocityController {
    params: ControllerParams,
    integral: [f64; 3],
    last_error: Option<[f64; 3]>,
}

impl VelocityController {
    pub fn new(params: &ControllerParams) -> Self {
        VelocityController { params: params.clone(), integral: [0.0; 3], last_error: None }
    }

    /// Thruster commands [port, starboard, vertical] for the command `cmd` at state `s`, `dt`
    /// seconds after the previous call.
    pub fn update(&mut self, vp: &VehicleParams, cmd: &VelocityCommand, s: &VehicleState, dt: f64) -> [f64; 3] {
        let e = [cmd.surge - s.nu[0], cmd.heave - s.nu[2], cmd.yaw_rate - s.nu[5]];
        let gains = [self.params.surge, self.params.heave, self.params.yaw_rate];
        let de = match self.last_error {
            Some(le) => [0, 1, 2].map(|i| (e[i] - le[i]) / dt),
            None => [0.0; 3],
        };
        self.last_error = Some(e);
        let ff = if self.params.feed_forward {
            let (phi, theta) = (s.eta[3], s.eta[4]);
            [
                (vp.linear_damping[0] + vp.quadratic_damping[0] * cmd.surge.abs()) * cmd.surge,
                (vp.linear_damping[2] + vp.quadratic_damping[2] * cmd.heave.abs()) * cmd.heave
                    - (vp.mass * GRAVITY - vp.buoyancy) * theta.cos() * phi.cos(),
                (vp.linear_damping[5] + vp.quadratic_damping[5] * cmd.yaw_rate.abs()) * cmd.yaw_rate,
            ]
        } else {
            [0.0; 3]
        };
        let demand = |integral: &[f64; 3]| -> [f64; 3] {
            [0, 1, 2].map(|i| ff[i] + gains[i].kp * e[i] + gains[i].ki * integral[i] + gains[i].kd * de[i])
        };
        let try_integral = [0, 1, 2].map(|i| self.integral[i] + e[i] * dt);
        let (_, sat) = allocate(vp, demand(&try_integral));
        // Conditional integration: keep a channel's integral only if it does not push further
        // into saturation.
        for i in 0..3 {
            if !(sat[i] && e[i] * self.integral[i] >= 0.0 && try_integral[i].abs() > self.integral[i].abs()) {
                self.integral[i] = try_integral[i];
            }
        }
        allocate(vp, demand(&self.integral)).0
    }
}

/// Thruster commands for a demand [X, Z, N]; also which channel [surge, heave, yaw] saturated.
pub fn allocate(vp: &VehicleParams, demand: [f64; 3]) -> ([f64; 3], [bool; 3]) {
    let [x, z, nz] = demand;
    let t0 = 0.5 * x + nz / (2.0 * vp.lever_arm);
    let t1 = 0.5 * x - nz / (2.0 * vp.lever_arm);
    let tmax = vp.max_thrust();
    let n = [vp.command_for(t0), vp.command_for(t1), vp.command_for(z)];
    let hsat = t0.abs() > tmax || t1.abs() > tmax;
    (n, [hsat, z.abs() > tmax, hsat])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_is_orthonormal_and_zyx() {
        let r = rotation(0.1, -0.2, 2.5);
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
            }
        }
        // Pure yaw of 90°: body x points east.
        let r = rotation(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let v = rotate(&r, [1.0, 0.0, 0.0]);
        assert!((v[0]).abs() < 1e-15 && (v[1] - 1.0).abs() < 1e-15);
    }

    #[test]
    fn drag_balances_thrust_at_terminal_speed() {
        // Full horizontal thrust, no rotation: terminal speed solves X_u u + X_|u|u u² = 2 T_max.
        let p = VehicleParams::default();
        let mut s = VehicleState { eta: [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], nu: [0.0; 6] };
        let mut tau = p.tau([p.command_limit, p.command_limit, 0.0]);
        tau[2] = -(p.mass * GRAVITY - p.buoyancy); // cancel net buoyancy
        for _ in 0..6000 {
            s = rk4_step(&p, &s, &tau, [0.0; 3], 0.01);
        }
        let (a, b, c) = (p.quadratic_damping[0], p.linear_damping[0], -2.0 * p.max_thrust());
        let u_term = (-b + (b * b - 4.0 * a * c).sqrt()) / (2.0 * a);
        assert!((s.nu[0] - u_term).abs() < 1e-6, "{} vs {u_term}", s.nu[0]);
        assert!(s.nu[1].abs() < 1e-12 && s.nu[5].abs() < 1e-12, "symmetric thrust must not turn");
        assert!((s.eta[2] - 5.0).abs() < 1e-9, "depth held by cancelled buoyancy");
    }

    #[test]
    fn positive_buoyancy_rises_and_restoring_rights_roll() {
        let p = VehicleParams::default();
        let mut s = VehicleState { eta: [0.0, 0.0, 5.0, 0.3, 0.0, 0.0], nu: [0.0; 6] };
        for _ in 0..3000 {
            s = rk4_step(&p, &s, &[0.0; 6], [0.0; 3], 0.01);
        }
        assert!(s.eta[2] < 4.0, "a buoyant vehicle rises: z = {}", s.eta[2]);
        assert!(s.eta[3].abs() < 0.05, "metacentric restoring damps roll: {}", s.eta[3]);
    }

    #[test]
    fn current_drifts_unpowered_vehicle() {
        let p = VehicleParams::default();
        let mut s = VehicleState { eta: [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], nu: [0.0; 6] };
        let mut tau = [0.0; 6];
        tau[2] = -(p.mass * GRAVITY - p.buoyancy);
        for _ in 0..5000 {
            s = rk4_step(&p, &s, &tau, [0.5, 0.0, 0.0], 0.01);
        }
        assert!((s.nu[0] - 0.5).abs() < 1e-3, "drifts with the water: u = {}", s.nu[0]);
    }

    #[test]
    fn thrust_and_command_are_inverse() {
        let p = VehicleParams::default();
        for t in [-15.0, -1.0, 0.0, 0.3, 19.9] {
            assert!((p.thrust(p.command_for(t)) - t).abs() < 1e-9);
        }
        assert_eq!(p.command_for(1e6), p.command_limit);
        assert_eq!(p.command_for(-1e6), -p.command_limit);
    }

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
    }
}
