//! TUM trajectory files (the output of most visual-SLAM systems) as a run's `positions` stream,
//! the measurement of the visual-SLAM problem variant ([`crate::runs::problem::Variant::VisualSlam`]).
//!
//! ## Format
//!
//! The TUM RGB-D benchmark's trajectory format: one pose per line,
//!
//! ```text
//! # timestamp tx ty tz qx qy qz qw
//! 1305031102.175304 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248
//! ```
//!
//! eight numbers separated by spaces or tabs: the time in seconds, the position and the
//! orientation quaternion (Hamilton, scalar last). Lines whose first non-blank character is `#`,
//! and blank lines, are skipped. Every other line must have exactly eight finite numbers, a
//! quaternion of unit norm (within [`QUATERNION_NORM_TOLERANCE`]) and a time later than the
//! previous pose's; otherwise [`read_tum`] fails with an error naming the (1-based) line. The
//! orientation is checked but not stored: the visual-SLAM variant measures positions only.
//!
//! ## Frames and clock: explicit, never guessed
//!
//! A SLAM system writes positions in its own map frame, which is not known from the file. The
//! caller says how to get to the run's world frame ([`TumOptions`]):
//! 1. an optional rigid alignment in the trajectory's own axes, `p' = R·p + t` (e.g. the SLAM
//!    map's pose in the world, found by the user);
//! 2. the world convention of the (aligned) positions, `frame`: NED (x north, y east, z down) or
//!    ENU (x east, y north, z up, REP-103); they are converted to the run's frame
//!    (`run.frame`; ENU ↔ NED swaps x and y and negates z).
//!
//! Times: `t_run = timestamp − time_offset_s`. A trajectory stamped with the recording's ROS
//! time (the usual case for a SLAM run on a bag) needs the bag's first record time, which the
//! import report gives as `start_time`; a trajectory already on the run's clock needs 0.

use thiserror::Error;

use crate::runs::model::{Frame, Run, Stream};

use super::frames::{self, Mat3};

/// Largest accepted | ‖q‖ − 1 | of a pose's quaternion.
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.05;

/// A TUM file that cannot be used: the line (1-based; 0 for the whole file) and the reason.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum TumError {
    #[error("TUM trajectory line {line}: {reason}")]
    Line { line: usize, reason: String },
    #[error("TUM trajectory: {0}")]
    File(String),
    #[error("TUM options: {field}: {reason}")]
    Option { field: String, reason: String },
}

/// A rigid transform `p' = R·p + t` in the trajectory's own axes.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Alignment {
    /// R, rows; must be a proper rotation.
    pub rotation: Mat3,
    /// t, m.
    pub translation: [f64; 3],
}

/// How to place a TUM trajectory in a run (no defaults for the frame: see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct TumOptions {
    /// World convention of the (aligned) positions.
    pub frame: Frame,
    /// Seconds subtracted from the timestamps to put them on the run's clock.
    pub time_offset_s: f64,
    /// Applied first, in the trajectory's axes; `None` = identity.
    pub alignment: Option<Alignment>,
}

/// The poses read from a file.
#[derive(Clone, Debug, PartialEq)]
pub struct TumTrajectory {
    /// Positions `[x, y, z]` in the target frame, times on the run's clock.
    pub positions: Stream,
    /// Comment and blank lines skipped.
    pub skipped_lines: usize,
}

fn check_options(o: &TumOptions) -> Result<(), TumError> {
    if !o.time_offset_s.is_finite() {
        return Err(TumError::Option { field: "time_offset_s".into(), reason: "must be a finite number of seconds".into() });
    }
    if let Some(a) = &o.alignment {
        if !frames::is_rotation(&a.rotation, 1e-6) {
            return Err(TumError::Option {
                field: "alignment.rotation".into(),
                reason: "must be a proper rotation matrix (orthonormal rows, determinant +1)".into(),
            });
        }
        if a.translation.iter().any(|v| !v.is_finite()) {
            return Err(TumError::Option { field: "alignment.translation".into(), reason: "must be finite".into() });
        }
    }
    Ok(())
}

/// Read a TUM trajectory (`text`) into positions in the world frame `target` (the run's
/// `frame`), as [`TumOptions`] says. Fails, naming the line, on any malformed pose; fails on a
/// file without poses.
pub fn read_tum(text: &str, options: &TumOptions, target: Frame) -> Result<TumTrajectory, TumError> {
    check_options(options)?;
    let mut t = Vec::new();
    let mut values = Vec::new();
    let mut skipped = 0;
    let mut last: Option<(f64, usize)> = None;
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let s = raw.trim();
        if s.is_empty() || s.starts_with('#') {
            skipped += 1;
            continue;
        }
        let bad = |reason: String| TumError::Line { line, reason };
        let fields: Vec<&str> = s.split_whitespace().collect();
        if fields.len() != 8 {
            return Err(bad(format!("expected 8 numbers `timestamp tx ty tz qx qy qz qw`, found {} fields", fields.len())));
        }
        const NAMES: [&str; 8] = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"];
        let mut v = [0.0f64; 8];
        for (j, f) in fields.iter().enumerate() {
            v[j] = f.parse::<f64>().map_err(|_| bad(format!("{} `{f}` is not a number", NAMES[j])))?;
            if !v[j].is_finite() {
                return Err(bad(format!("{} `{f}` is not finite", NAMES[j])));
            }
        }
        let qn = (v[4] * v[4] + v[5] * v[5] + v[6] * v[6] + v[7] * v[7]).sqrt();
        if (qn - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(bad(format!("quaternion norm {qn:.4} is not 1 (tolerance {QUATERNION_NORM_TOLERANCE})")));
        }
        let time = v[0] - options.time_offset_s;
        if let Some((prev, prev_line)) = last {
            if !(time > prev) {
                return Err(bad(format!("timestamp {} is not after the previous pose's (line {prev_line})", fields[0])));
            }
        }
        last = Some((time, line));
        let mut p = [v[1], v[2], v[3]];
        if let Some(a) = &options.alignment {
            let r = &a.rotation;
            p = [0, 1, 2].map(|row| r[row][0] * p[0] + r[row][1] * p[1] + r[row][2] * p[2] + a.translation[row]);
        }
        if options.frame != target {
            // ENU ↔ NED: swap x and y, negate z (its own inverse).
            p = frames::apply(&frames::ENU_NED, p);
        }
        t.push(time);
        values.push(p.to_vec());
    }
    if t.is_empty() {
        return Err(TumError::File("no poses (only comments or blank lines)".into()));
    }
    Ok(TumTrajectory { positions: Stream::new(&["x", "y", "z"], t, values), skipped_lines: skipped })
}

/// Store `trajectory` as `run.positions` after checking that it overlaps the run's other
/// streams in time (a trajectory on the wrong clock is the usual mistake: the error gives both
/// spans). Replaces any positions the run had.
pub fn attach_positions(run: &mut Run, trajectory: &TumTrajectory) -> Result<(), TumError> {
    let p = &trajectory.positions;
    let (a, b) = (p.t[0], *p.t.last().unwrap());
    let spans: Vec<(f64, f64)> = [&run.dvl_velocity, &run.ranges, &run.attitude, &run.inputs]
        .into_iter()
        .flatten()
        .filter(|s| !s.is_empty())
        .map(|s| (s.t[0], *s.t.last().unwrap()))
        .collect();
    if let Some((c, d)) = spans.iter().copied().reduce(|x, y| (x.0.min(y.0), x.1.max(y.1))) {
        if b < c || a > d {
            return Err(TumError::File(format!(
                "its times [{a:.3}, {b:.3}] s (after the time offset) do not overlap the run's streams [{c:.3}, {d:.3}] s: check the time offset / clock"
            )));
        }
    }
    run.positions = Some(p.clone());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(frame: Frame) -> TumOptions {
        TumOptions { frame, time_offset_s: 0.0, alignment: None }
    }

    #[test]
    fn parses_poses_and_skips_comments() {
        let text = "# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n\n100.0 1 2 3 0 0 0 1\n  # indented comment\n100.5\t1.5 2.5 3.5 0 0 0.7071068 0.7071068\n";
        let o = TumOptions { time_offset_s: 100.0, ..opts(Frame::Ned) };
        let tr = read_tum(text, &o, Frame::Ned).unwrap();
        assert_eq!(tr.skipped_lines, 4);
        assert_eq!(tr.positions.t, vec![0.0, 0.5]);
        assert_eq!(tr.positions.columns, vec!["x", "y", "z"]);
        assert_eq!(tr.positions.values[1], vec![Some(1.5), Some(2.5), Some(3.5)]);
    }

    #[test]
    fn enu_positions_become_ned_and_the_alignment_comes_first() {
        let tr = read_tum("0 1 2 3 0 0 0 1\n", &opts(Frame::Enu), Frame::Ned).unwrap();
        assert_eq!(tr.positions.values[0], vec![Some(2.0), Some(1.0), Some(-3.0)]);
        // Same frame: untouched.
        let tr = read_tum("0 1 2 3 0 0 0 1\n", &opts(Frame::Enu), Frame::Enu).unwrap();
        assert_eq!(tr.positions.values[0], vec![Some(1.0), Some(2.0), Some(3.0)]);
        // 90° about z, then +10 in x, then ENU → NED.
        let a = Alignment { rotation: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], translation: [10.0, 0.0, 0.0] };
        let o = TumOptions { alignment: Some(a), ..opts(Frame::Enu) };
        let tr = read_tum("0 1 0 0 0 0 0 1\n", &o, Frame::Ned).unwrap();
        assert_eq!(tr.positions.values[0], vec![Some(1.0), Some(10.0), Some(-0.0)]);
    }

    #[test]
    fn bad_lines_name_their_line_number() {
        let o = opts(Frame::Ned);
        let cases = [
            ("# c\n0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n", 3, "found 7 fields"),
            ("0 1 2 x 0 0 0 1\n", 1, "tz `x` is not a number"),
            ("0 1 2 3 0 0 0 1\n\n0 1 2 3 0 0 0 1\n", 3, "not after the previous pose's (line 1)"),
            ("0 1 2 3 0 0 0 2\n", 1, "quaternion norm"),
            ("0 1 2 NaN 0 0 0 1\n", 1, "tz `NaN` is not finite"),
        ];
        for (text, line, msg) in cases {
            let e = read_tum(text, &o, Frame::Ned).unwrap_err();
            match &e {
                TumError::Line { line: l, reason } => {
                    assert_eq!(*l, line, "{e}");
                    assert!(reason.contains(msg), "{e}");
                }
                other => panic!("expected a line error, got {other}"),
            }
            assert!(e.to_string().starts_with(&format!("TUM trajectory line {line}:")), "{e}");
        }
        assert!(matches!(read_tum("# only\n\n", &o, Frame::Ned), Err(TumError::File(_))));
        let bad = TumOptions { alignment: Some(Alignment { rotation: [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation: [0.0; 3] }), ..o };
        assert!(matches!(read_tum("0 1 2 3 0 0 0 1\n", &bad, Frame::Ned), Err(TumError::Option { field, .. }) if field == "alignment.rotation"));
    }

    #[test]
    fn attaching_checks_the_clock() {
        let mut run = Run { name: "r".into(), dvl_velocity: Some(Stream::new(&["u", "v", "w"], vec![0.0, 10.0], vec![vec![1.0, 0.0, 0.0]; 2])), ..Default::default() };
        let far = read_tum("1000 1 2 3 0 0 0 1\n1001 1 2 3 0 0 0 1\n", &opts(Frame::Ned), Frame::Ned).unwrap();
        let e = attach_positions(&mut run, &far).unwrap_err();
        assert!(e.to_string().contains("do not overlap"), "{e}");
        assert!(run.positions.is_none());
        let near = read_tum("1 1 2 3 0 0 0 1\n2 1 2 3 0 0 0 1\n", &opts(Frame::Ned), Frame::Ned).unwrap();
        attach_positions(&mut run, &near).unwrap();
        run.validate().unwrap();
        assert_eq!(run.positions.as_ref().unwrap().len(), 2);
    }
}
