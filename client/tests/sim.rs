//! Simulator physics and determinism checks.

use sdpgd_client::sim::current::CurrentParams;
use sdpgd_client::sim::mission::Mission;
use sdpgd_client::sim::seabed::SeabedParams;
use sdpgd_client::sim::sensors::SensorParams;
use sdpgd_client::sim::{SimConfig, simulate};
use sdpgd_client::seabed_stats;

/// Speed tolerance of the velocity PID after settling, m/s.
const SPEED_TOLERANCE: f64 = 0.02;

fn quiet_sensors() -> SensorParams {
    SensorParams { range_std: 0.0, dropout_probability: 0.0, ..Default::default() }
}

#[test]
fn straight_run_holds_commanded_speed() {
    let cfg = SimConfig { duration: 60.0, seed: 1, ..Default::default() };
    let sim = simulate(&cfg).unwrap();
    let mut worst: f64 = 0.0;
    for (t, s) in &sim.trajectory {
        if *t >= 15.0 {
            worst = worst.max((s.nu[0] - 1.0).abs());
            assert!((s.eta[2] - 5.0).abs() < 0.05, "depth hold: z = {} at t = {t}", s.eta[2]);
            assert!(s.eta[1].abs() < 0.05 && s.eta[5].abs() < 0.01, "stays on the line: y = {}, ψ = {}", s.eta[1], s.eta[5]);
        }
    }
    assert!(worst < SPEED_TOLERANCE, "surge deviates by {worst} m/s after settling");
    let (t_end, s_end) = sim.trajectory.last().unwrap();
    assert!((*t_end - 60.0).abs() < 1e-9);
    assert!(s_end.eta[0] > 52.0 && s_end.eta[0] < 60.0, "travelled {} m in 60 s", s_end.eta[0]);
    // The thesis' horizontal commands run near saturation; ours need most of the thrust but
    // not all of it at 1 m/s.
    assert!(sim.report.saturated_fraction < 0.2, "saturated {}", sim.report.saturated_fraction);
}

#[test]
fn current_with_the_motion_is_compensated_by_the_controller() {
    let cfg = SimConfig { duration: 60.0, current: CurrentParams::along_x(0.2, true), ..Default::default() };
    let sim = simulate(&cfg).unwrap();
    let late: Vec<f64> = sim.trajectory.iter().filter(|(t, _)| *t >= 20.0).map(|(_, s)| s.nu[0]).collect();
    let mean = late.iter().sum::<f64>() / late.len() as f64;
    assert!((mean - 1.0).abs() < SPEED_TOLERANCE, "ground speed {mean}");
    let gt = sim.run.ground_truth.as_ref().unwrap().current.as_ref().unwrap();
    let cx: Vec<f64> = gt.column(0);
    let m = cx.iter().sum::<f64>() / cx.len() as f64;
    assert!((m - 0.2).abs() < 0.05, "recorded current {m}");
}

/// Independent beam geometry: rotation built from elementary rotations multiplied out
/// numerically, root by a fine uniform scan, then bisection within the bracket.
fn independent_range(sim: &sdpgd_client::sim::Simulation, pos: [f64; 3], att: [f64; 3], beam: [f64; 3]) -> Option<f64> {
    let (r, p, y) = (att[0], att[1], att[2]);
    let rx = [[1.0, 0.0, 0.0], [0.0, r.cos(), -r.sin()], [0.0, r.sin(), r.cos()]];
    let ry = [[p.cos(), 0.0, p.sin()], [0.0, 1.0, 0.0], [-p.sin(), 0.0, p.cos()]];
    let rz = [[y.cos(), -y.sin(), 0.0], [y.sin(), y.cos(), 0.0], [0.0, 0.0, 1.0]];
    let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| {
        let mut c = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    };
    let rot = mul(mul(rz, ry), rx);
    let d: Vec<f64> = (0..3).map(|i| (0..3).map(|j| rot[i][j] * beam[j]).sum()).collect();
    let f = |s: f64| pos[2] + s * d[2] - sim.seabed.height(pos[0] + s * d[0], pos[1] + s * d[1]);
    let h = 1e-3;
    let mut prev = f(0.0);
    let mut s = 0.0;
    while s < 40.0 {
        let next = f(s + h);
        if prev < 0.0 && next >= 0.0 {
            // Bisection inside the scan's bracket (the seabed is curved within a scan step where
            // the beam meets a slope at a grazing angle; one linear step is not enough).
            let (mut lo, mut hi) = (s, s + h);
            for _ in 0..50 {
                let mid = 0.5 * (lo + hi);
                if f(mid) >= 0.0 {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return Some(0.5 * (lo + hi));
        }
        prev = next;
        s += h;
    }
    None
}

#[test]
fn noise_free_ranges_equal_geometry() {
    let cfg = SimConfig { duration: 20.0, seabed: SeabedParams { distortion: 8, seed: 5, ..Default::default() }, sensors: quiet_sensors(), ..Default::default() };
    let sim = simulate(&cfg).unwrap();
    let run = &sim.run;
    let meas = run.ranges.as_ref().unwrap();
    let gt = run.ground_truth.as_ref().unwrap();
    let truth = gt.ranges.as_ref().unwrap();
    assert_eq!(meas, truth, "with σ = 0 and no dropouts the measured ranges are the true ranges");
    let beams = cfg.sensors.beam_directions();
    let pos = gt.position.as_ref().unwrap();
    let att = gt.attitude.as_ref().unwrap();
    let mut checked = 0;
    for (k, t) in meas.t.iter().enumerate().step_by(7) {
        // Ground truth is at 20 Hz, the DVL at 6.67 Hz (every third ground-truth sample).
        let g = pos.t.iter().position(|tg| (tg - t).abs() < 1e-9).expect("DVL times are on the ground-truth grid");
        let p = [0, 1, 2].map(|i| pos.values[g][i].unwrap());
        let a = [0, 1, 2].map(|i| att.values[g][i].unwrap());
        for (j, b) in beams.iter().enumerate() {
            let r = meas.values[k][j].expect("5 m altitude is within range");
            let r_ind = independent_range(&sim, p, a, *b).unwrap();
            assert!((r - r_ind).abs() < 1e-5, "t = {t}, beam {j}: simulator {r} vs independent {r_ind}");
            checked += 1;
        }
    }
    assert!(checked > 40);
}

#[test]
fn flat_seabed_ranges_are_altitude_over_cosine() {
    let cfg = SimConfig {
        duration: 10.0,
        seabed: SeabedParams { relief: 0.0, mean_depth: 11.0, ..Default::default() },
        sensors: quiet_sensors(),
        ..Default::default()
    };
    let sim = simulate(&cfg).unwrap();
    let gt = sim.run.ground_truth.as_ref().unwrap();
    let meas = sim.run.ranges.as_ref().unwrap();
    let pos = gt.position.as_ref().unwrap();
    let att = gt.attitude.as_ref().unwrap();
    for (k, t) in meas.t.iter().enumerate() {
        let g = pos.t.iter().position(|tg| (tg - t).abs() < 1e-9).unwrap();
        let z = pos.values[g][2].unwrap();
        let (roll, pitch) = (att.values[g][0].unwrap(), att.values[g][1].unwrap());
        // Altimeter along body z: world z-component cos φ cos θ.
        let alt = meas.values[k][4].unwrap();
        assert!((alt - (11.0 - z) / (roll.cos() * pitch.cos())).abs() < 1e-8, "t = {t}: {alt}");
    }
    // The attitude stays near level, so the slant beams are ≈ altitude / cos 30°.
    let r0 = meas.values[meas.t.len() / 2][0].unwrap();
    assert!((r0 - 6.0 / 30f64.to_radians().cos()).abs() < 0.05, "{r0}");
}

#[test]
fn seeds_reproduce_runs_bit_for_bit() {
    let cfg = |seed| SimConfig {
        duration: 15.0,
        seed,
        current: CurrentParams::along_x(0.6, true),
        sensors: SensorParams { range_std: 0.1, turbidity: 0.8, ..Default::default() },
        ..Default::default()
    };
    let a = serde_json::to_string(&simulate(&cfg(42)).unwrap().run).unwrap();
    let b = serde_json::to_string(&simulate(&cfg(42)).unwrap().run).unwrap();
    let c = serde_json::to_string(&simulate(&cfg(43)).unwrap().run).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, c);
    // Different seeds change the noise, not the seabed.
    let ra = simulate(&cfg(42)).unwrap();
    let rc = simulate(&cfg(43)).unwrap();
    assert_eq!(ra.run.seabed_id, rc.run.seabed_id);
    assert_ne!(ra.run.ranges, rc.run.ranges);
}

#[test]
fn range_noise_and_snr_are_as_requested() {
    let cfg = SimConfig { duration: 55.0, sensors: SensorParams { range_std: 0.5, dropout_probability: 0.0, ..Default::default() }, ..Default::default() };
    let sim = simulate(&cfg).unwrap();
    let meas = sim.run.ranges.as_ref().unwrap();
    let truth = sim.run.ground_truth.as_ref().unwrap().ranges.as_ref().unwrap();
    let mut e2 = 0.0;
    let mut n = 0;
    for (m, t) in meas.values.iter().zip(&truth.values) {
        for (a, b) in m.iter().zip(t) {
            if let (Some(a), Some(b)) = (a, b) {
                e2 += (a - b).powi(2);
                n += 1;
            }
        }
    }
    let std = (e2 / n as f64).sqrt();
    assert!((std - 0.5).abs() < 0.03, "range noise std {std} over {n} samples");
    // Ranges ≈ 5.8 m: SNR ≈ 10 log10(5.8² / 0.25) ≈ 21 dB.
    let snr = sim.report.snr_db.unwrap();
    assert!(snr > 19.0 && snr < 23.0, "SNR {snr} dB");
}

#[test]
fn dropouts_become_null_and_dvl_needs_three_beams() {
    let cfg = SimConfig { duration: 30.0, sensors: SensorParams { dropout_probability: 0.3, ..Default::default() }, ..Default::default() };
    let sim = simulate(&cfg).unwrap();
    let ranges = sim.run.ranges.as_ref().unwrap();
    let nulls: usize = ranges.values.iter().map(|r| r.iter().filter(|v| v.is_none()).count()).sum();
    let total = ranges.values.len() * ranges.columns.len();
    let frac = nulls as f64 / total as f64;
    assert!((frac - 0.3).abs() < 0.05, "dropout fraction {frac}");
    assert_eq!(nulls, sim.report.range_dropouts);
    let dvl = sim.run.dvl_velocity.as_ref().unwrap();
    for (r, v) in ranges.values.iter().zip(&dvl.values) {
        let ok = r.iter().take(4).filter(|x| x.is_some()).count() >= 3;
        assert_eq!(v[0].is_some(), ok);
    }
    // The run round-trips through the service's JSON model.
    let json = serde_json::to_string(&sim.run).unwrap();
    let back: sdpgd_server::runs::Run = serde_json::from_str(&json).unwrap();
    back.validate().unwrap();
    assert_eq!(back, sim.run);
}

#[test]
fn higher_distortion_gives_rougher_profile_under_the_vehicle() {
    // The relief amplitude is the same at every level; the warp makes the profile change faster.
    let mut last = 0.0;
    for d in [0u8, 3, 7, 12] {
        let cfg = SimConfig { duration: 40.0, seabed: SeabedParams { distortion: d, seed: 9, ..Default::default() }, ..Default::default() };
        let sim = simulate(&cfg).unwrap();
        let z = sim.run.ground_truth.as_ref().unwrap().seabed.as_ref().unwrap().column(0);
        // Roughness of the profile: RMS of the first differences.
        let rough = (z.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum::<f64>() / (z.len() - 1) as f64).sqrt();
        assert!(rough > last, "distortion {d}: profile roughness {rough} not above {last}");
        last = rough;
    }
}

fn runs_dir() -> Option<std::path::PathBuf> {
    let manifest = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [manifest.join("../../shared/data/thesis-runs"), std::path::PathBuf::from("/work/shared/data/thesis-runs")]
        .into_iter()
        .find(|d| d.join("manifest.csv").is_file())
}

/// Simulated straight runs per level in the comparison with the recordings.
const SEEDS: u64 = 8;

/// The issue-17 tolerance: at every level with recordings, the simulator's mean relief std
/// within ±25 % of the recorded one and its γ-ratios at 0.5 m and 2 m within ±0.15.
#[test]
fn simulated_seabeds_match_the_recorded_levels() {
    let Some(dir) = runs_dir() else {
        eprintln!("SKIPPED: ../shared/data/thesis-runs not found beside the checkout");
        return;
    };
    let (recorded, rows) = seabed_stats::compare_with_recordings(&dir, None, &SeabedParams::default(), SEEDS).unwrap();
    let levels: Vec<u8> = recorded.iter().map(|l| l.level).collect();
    assert_eq!(levels, [0, 2, 4, 7, 10], "the shared manifest's levels");
    let table = seabed_stats::table_markdown(&rows);
    eprintln!("{table}");
    assert!(rows.iter().all(|r| r.failures.is_empty()), "out of tolerance:\n{table}");
}

/// Levels without recordings lie on the same curve: the shape statistics rise with the level
/// (the warp), the relief amplitude does not follow the level.
#[test]
fn every_level_is_one_construction() {
    let base = SeabedParams::default();
    let stats: Vec<_> = (0..=12u8).step_by(3).map(|d| (d, seabed_stats::simulated_level(&base, d, 4).unwrap())).collect();
    for w in stats.windows(2) {
        let ((d0, a), (d1, b)) = (&w[0], &w[1]);
        assert!(b.gamma_ratio[0] > a.gamma_ratio[0], "γ-ratio at 0.5 m: D{d1} {} not above D{d0} {}", b.gamma_ratio[0], a.gamma_ratio[0]);
    }
    let stds: Vec<f64> = stats.iter().map(|(_, s)| s.relief_std).collect();
    let (lo, hi) = stds.iter().fold((f64::INFINITY, 0.0f64), |(l, h), s| (l.min(*s), h.max(*s)));
    assert!(hi < 2.5 * lo, "relief std over the levels {stds:?}: the amplitude is not a function of the level");
}

#[test]
fn other_missions_fly() {
    let lawn = SimConfig { duration: 400.0, mission: Mission::lawnmower(3, 30.0, 8.0), ..Default::default() };
    let sim = simulate(&lawn).unwrap();
    assert!(sim.report.duration < 400.0, "the survey ends when its last track is done");
    let (_, end) = sim.trajectory.last().unwrap();
    assert!((end.eta[0] - 30.0).abs() < 3.0 && (end.eta[1] - 16.0).abs() < 3.0, "ends at the third track's end: {:?}", end.eta);

    let station = SimConfig { duration: 120.0, mission: Mission::station(), current: CurrentParams::along_x(0.3, true), ..Default::default() };
    let sim = simulate(&station).unwrap();
    let late: Vec<f64> = sim.trajectory.iter().filter(|(t, _)| *t > 60.0).map(|(_, s)| (s.eta[0].powi(2) + s.eta[1].powi(2)).sqrt()).collect();
    let worst = late.iter().cloned().fold(0.0, f64::max);
    assert!(worst < 3.0, "station keeping in a 0.3 m/s current drifts {worst} m");

    let chirp = SimConfig { duration: 60.0, mission: Mission::chirp(), ..Default::default() };
    let sim = simulate(&chirp).unwrap();
    let u: Vec<f64> = sim.trajectory.iter().map(|(_, s)| s.nu[0]).collect();
    let (lo, hi) = u.iter().skip(500).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
    assert!(hi - lo > 0.3, "chirp excites the surge: range {lo}..{hi}");
}

#[test]
fn bad_config_is_a_typed_error() {
    let e = simulate(&SimConfig { duration: -1.0, ..Default::default() }).err().unwrap();
    assert_eq!(e.field, "duration");
    let e = simulate(&SimConfig { sensors: SensorParams { range_std: f64::NAN, ..Default::default() }, ..Default::default() }).err().unwrap();
    assert_eq!(e.field, "sensors.range_std");
    let e = simulate(&SimConfig { seabed: SeabedParams { distortion: 20, ..Default::default() }, ..Default::default() }).err().unwrap();
    assert_eq!(e.field, "seabed.distortion");
}
