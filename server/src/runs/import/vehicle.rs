//! Vehicle profiles: which topic plays which role, and how each sensor is mounted, as data.
//!
//! A profile is a TOML (or JSON) document ([`VehicleProfile`]); the format and a worked example
//! for a vehicle with a standard body-frame DVL are in `docs/vehicle-profiles.md`. The Desistek
//! SAGA of UUV Simulator (the thesis' runs) is the built-in default, `server/profiles/desistek_saga.toml`,
//! read from that file at build time ([`builtin`]); nothing about the vehicle is written in code.
//!
//! Mountings are written in the profile's `body` convention, FRD (x forward, y right, z down) or
//! FLU (REP-103 `base_link`: x forward, y left, z up), and held in FRD once loaded
//! ([`SensorGeometry`]); the importer turns them into the run's body frame.

use std::sync::LazyLock;

use serde::{Deserialize, Serialize};

use super::frames::{self, Mat3};
use super::{ImportError, InputColumns, TopicMapping, opt_err};
use crate::runs::model::InputKind;

/// The built-in profiles, by name: (name, TOML text).
const BUILTIN: &[(&str, &str)] = &[("desistek_saga", include_str!("../../../profiles/desistek_saga.toml"))];

/// The name of the default profile.
pub const DEFAULT_PROFILE: &str = "desistek_saga";

static DEFAULT: LazyLock<LoadedProfile> = LazyLock::new(|| {
    let text = builtin(DEFAULT_PROFILE).expect("the default profile is built in");
    parse_profile(text).expect("the built-in default profile parses (a unit test checks it)")
});

/// The default profile, loaded.
pub fn default_profile() -> &'static LoadedProfile {
    &DEFAULT
}

/// The TOML text of built-in profile `name`, if there is one.
pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// Body-frame convention of a profile's mountings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BodyConvention {
    /// x forward, y right (starboard), z down.
    Frd,
    /// x forward, y left (port), z up (REP-103 `base_link`).
    Flu,
}

/// A role of the run the importer fills from a topic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    VelocityCommand,
    ThrusterCommands,
    Dvl,
    Ranges,
    Attitude,
    GroundTruth,
    Current,
}

impl Role {
    pub const ALL: [Role; 7] = [Role::VelocityCommand, Role::ThrusterCommands, Role::Dvl, Role::Ranges, Role::Attitude, Role::GroundTruth, Role::Current];

    /// The role's name, as profiles and options spell it.
    pub fn name(self) -> &'static str {
        match self {
            Role::VelocityCommand => "velocity_command",
            Role::ThrusterCommands => "thruster_commands",
            Role::Dvl => "dvl",
            Role::Ranges => "ranges",
            Role::Attitude => "attitude",
            Role::GroundTruth => "ground_truth",
            Role::Current => "current",
        }
    }

    /// Parse a role name (also the options' aliases `cmd_vel`, `thrusters`, `imu`, `pose_gt`).
    pub fn parse(s: &str) -> Option<Role> {
        match s.trim() {
            "velocity_command" | "cmd_vel" => Some(Role::VelocityCommand),
            "thruster_commands" | "thrusters" => Some(Role::ThrusterCommands),
            "dvl" => Some(Role::Dvl),
            "ranges" => Some(Role::Ranges),
            "attitude" | "imu" => Some(Role::Attitude),
            "ground_truth" | "pose_gt" => Some(Role::GroundTruth),
            "current" => Some(Role::Current),
            _ => None,
        }
    }
}

/// Where each sensor sits, in the FRD body frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorGeometry {
    /// Rotation DVL frame → FRD body (rows); a proper rotation.
    pub dvl_to_body: Mat3,
    /// Where the DVL sits: its lever arm from the body origin, metres, FRD body. Zero (the
    /// default) takes the DVL's velocity as the body origin's; otherwise the importer removes
    /// ω × r with the body rate ω of the attitude topic (`v_body = R·v_dvl − ω × r`).
    #[serde(default)]
    pub dvl_lever_arm: [f64; 3],
    /// Direction of each `topics.ranges` beam (unit vectors, FRD body), in order; empty when the
    /// profile gives none.
    #[serde(default)]
    pub beams: Vec<[f64; 3]>,
}

impl Default for SensorGeometry {
    fn default() -> Self {
        default_profile().sensors.clone()
    }
}

/// A profile document as written (TOML or JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleProfile {
    /// Short name, reported with every run imported with it.
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Convention of `dvl.rotation` and `beams`.
    pub body: BodyConvention,
    pub topics: ProfileTopics,
    /// The DVL's mounting; required when `topics.dvl` is set.
    #[serde(default)]
    pub dvl: Option<DvlMounting>,
    /// One per `topics.ranges` entry, in order, or none.
    #[serde(default)]
    pub beams: Vec<BeamMounting>,
}

/// A profile's topics: a role left out is not in the vehicle's recordings (no defaults here).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileTopics {
    #[serde(default)]
    pub namespace: String,
    pub input: InputKind,
    #[serde(default)]
    pub velocity_command: Option<String>,
    #[serde(default)]
    pub input_columns: InputColumns,
    #[serde(default)]
    pub thruster_commands: Vec<String>,
    #[serde(default)]
    pub dvl: Option<String>,
    #[serde(default)]
    pub ranges: Vec<String>,
    #[serde(default)]
    pub attitude: Option<String>,
    #[serde(default)]
    pub ground_truth: Option<String>,
    #[serde(default)]
    pub current: Option<String>,
    /// Roles that may be absent from a recording.
    #[serde(default)]
    pub optional: Vec<Role>,
}

/// How the DVL is mounted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DvlMounting {
    /// Rotation DVL frame → body (rows), in the profile's `body` convention. A DVL that reports
    /// in the body frame has the identity.
    pub rotation: Mat3,
    /// The DVL's position relative to the body origin, metres, in the profile's `body`
    /// convention; left out, zero.
    #[serde(default)]
    pub lever_arm: Option<[f64; 3]>,
}

/// How one range beam points: a unit vector, or tilt and azimuth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BeamMounting {
    /// Unit vector in the body frame (profile convention).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<[f64; 3]>,
    /// Angle from straight down (FRD +z, FLU −z), degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tilt_deg: Option<f64>,
    /// Angle from body x towards body y, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub azimuth_deg: Option<f64>,
}

/// A profile checked and converted: the importer's topic mapping and the FRD sensor geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadedProfile {
    pub name: String,
    pub description: String,
    pub topics: TopicMapping,
    pub sensors: SensorGeometry,
}

/// Parse a profile document, TOML or JSON (a document starting with `{` is JSON), and check it.
pub fn parse_profile(text: &str) -> Result<LoadedProfile, ImportError> {
    let doc: VehicleProfile = if text.trim_start().starts_with('{') {
        serde_json::from_str(text).map_err(|e| opt_err("profile", format!("not a valid profile (JSON): {e}")))?
    } else {
        toml::from_str(text).map_err(|e| opt_err("profile", format!("not a valid profile (TOML): {}", e.to_string().trim_end())))?
    };
    load(doc)
}

/// A profile by built-in name or as a document.
pub fn resolve_profile(value: &str) -> Result<LoadedProfile, ImportError> {
    let v = value.trim();
    if let Some(text) = builtin(v) {
        return parse_profile(text);
    }
    if v.contains('=') || v.starts_with('{') || v.contains('\n') {
        return parse_profile(v);
    }
    let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
    Err(opt_err("profile", format!("`{v}` is neither a built-in profile ({}) nor a profile document (TOML or JSON)", names.join(", "))))
}

/// Convert a vector or rotation target from the profile's convention to FRD.
fn to_frd(body: BodyConvention) -> Mat3 {
    match body {
        BodyConvention::Frd => frames::IDENTITY,
        BodyConvention::Flu => frames::FLU_FRD,
    }
}

fn load(p: VehicleProfile) -> Result<LoadedProfile, ImportError> {
    if p.name.trim().is_empty() {
        return Err(opt_err("profile.name", "must not be empty"));
    }
    let b = to_frd(p.body);
    let (dvl_to_body, dvl_lever_arm) = match (&p.topics.dvl, &p.dvl) {
        (_, Some(m)) => {
            if !frames::is_rotation(&m.rotation, 1e-6) {
                return Err(opt_err("profile.dvl.rotation", "must be a proper rotation matrix (orthonormal rows, determinant +1)"));
            }
            let r = m.lever_arm.unwrap_or([0.0; 3]);
            if let Some(reason) = lever_arm_problem(r) {
                return Err(opt_err("profile.dvl.lever_arm", reason));
            }
            (frames::mul(&b, &m.rotation), frames::apply(&b, r))
        }
        (Some(_), None) => {
            return Err(opt_err(
                "profile.dvl",
                "missing: `topics.dvl` is set, so the profile must say how the DVL is mounted (`[dvl] rotation = ...`; a DVL that reports in the body frame has the identity)",
            ))
        }
        (None, None) => (frames::IDENTITY, [0.0; 3]),
    };
    if !p.beams.is_empty() && p.beams.len() != p.topics.ranges.len() {
        return Err(opt_err(
            "profile.beams",
            format!("has {} beams for {} `topics.ranges` topics (one per topic, in order, or none)", p.beams.len(), p.topics.ranges.len()),
        ));
    }
    let beams = p
        .beams
        .iter()
        .enumerate()
        .map(|(i, m)| beam_direction(m, p.body).map(|d| frames::apply(&b, d)).map_err(|r| opt_err(&format!("profile.beams[{i}]"), r)))
        .collect::<Result<Vec<_>, _>>()?;
    let t = p.topics;
    let topics = TopicMapping {
        namespace: t.namespace,
        input: t.input,
        velocity_command: t.velocity_command,
        input_columns: t.input_columns,
        thruster_commands: t.thruster_commands,
        dvl: t.dvl,
        ranges: t.ranges,
        attitude: t.attitude,
        ground_truth: t.ground_truth,
        current: t.current,
        optional: t.optional,
    };
    Ok(LoadedProfile { name: p.name, description: p.description, topics, sensors: SensorGeometry { dvl_to_body, dvl_lever_arm, beams } })
}

/// Largest lever arm accepted, metres: a sensor further from the body origin is a typo (or
/// millimetres), not a vehicle.
pub const MAX_LEVER_ARM_M: f64 = 100.0;

/// Why `r` is not a lever arm (non-finite, or beyond [`MAX_LEVER_ARM_M`]), if it is not.
pub fn lever_arm_problem(r: [f64; 3]) -> Option<String> {
    if r.iter().any(|x| !x.is_finite()) {
        return Some(format!("must be three finite numbers of metres (is {r:?})"));
    }
    let n = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    (n > MAX_LEVER_ARM_M).then(|| format!("is {n} m from the body origin; give it in metres (at most {MAX_LEVER_ARM_M} m)"))
}

/// A beam's unit vector in the profile's convention.
fn beam_direction(m: &BeamMounting, body: BodyConvention) -> Result<[f64; 3], String> {
    let down = match body {
        BodyConvention::Frd => 1.0,
        BodyConvention::Flu => -1.0,
    };
    let d = match (m.direction, m.tilt_deg, m.azimuth_deg) {
        (Some(d), None, None) => {
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
                return Err(format!("direction must be a unit vector (its norm is {n})"));
            }
            d.map(|x| x / n)
        }
        (None, Some(tilt), Some(az)) => {
            if !(tilt.is_finite() && (0.0..90.0).contains(&tilt)) {
                return Err(format!("tilt_deg must be in [0, 90) degrees from straight down (is {tilt})"));
            }
            if !az.is_finite() {
                return Err("azimuth_deg must be a number of degrees".into());
            }
            let (st, ct) = tilt.to_radians().sin_cos();
            let (sa, ca) = az.to_radians().sin_cos();
            [st * ca, st * sa, down * ct]
        }
        _ => return Err("give either `direction` or both `tilt_deg` and `azimuth_deg`".into()),
    };
    if d[2] * down <= 0.0 {
        return Err("must point below the body's horizontal plane".into());
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_profile_is_the_thesis_vehicle() {
        let p = default_profile();
        assert_eq!(p.name, "desistek_saga");
        assert_eq!(p.topics.namespace, "/desistek_saga");
        assert_eq!(p.topics.ranges.len(), 4);
        assert_eq!(p.sensors.dvl_to_body, frames::SAGA_DVL_TO_FRD);
        assert_eq!(p.sensors.dvl_lever_arm, [0.0; 3], "the thesis imports stay as they were");
        // UUV Simulator's DVL macro: sonars 0.52 rad off the DVL's boresight in a "+" pattern,
        // forward, left, aft, right (FRD), not the simulator's Janus "x".
        let (s, c) = 0.52f64.sin_cos();
        let plus = [[s, 0.0, c], [0.0, -s, c], [-s, 0.0, c], [0.0, s, c]];
        assert_eq!(p.sensors.beams.len(), 4);
        for (a, b) in p.sensors.beams.iter().zip(plus) {
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-7), "{a:?} vs {b:?}");
        }
        assert!(p.topics.optional.is_empty());
    }

    #[test]
    fn an_flu_profile_is_held_in_frd() {
        let text = r#"
            name = "flu-vehicle"
            body = "flu"
            [topics]
            input = "velocity_command"
            velocity_command = "/cmd_vel"
            dvl = "/dvl/twist"
            ranges = ["/alt"]
            [dvl]
            rotation = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
            lever_arm = [0.5, 0.1, -0.3]
            [[beams]]
            direction = [0, 0, -1]
        "#;
        let p = parse_profile(text).unwrap();
        assert_eq!(p.sensors.dvl_to_body, frames::FLU_FRD);
        // 0.5 m ahead, 0.1 m to port, 0.3 m below: FRD (0.5, −0.1, 0.3).
        assert_eq!(p.sensors.dvl_lever_arm, [0.5, -0.1, 0.3]);
        assert_eq!(p.sensors.beams, vec![[0.0, 0.0, 1.0]]);
        assert!(p.topics.attitude.is_none() && p.topics.ground_truth.is_none(), "no defaults leak in");
        // The same as JSON.
        let json = r#"{"name": "j", "body": "flu", "topics": {"input": "velocity_command", "velocity_command": "/cmd_vel"}}"#;
        assert_eq!(parse_profile(json).unwrap().name, "j");
    }

    #[test]
    fn bad_profiles_name_the_field() {
        let field = |text: &str| parse_profile(text).unwrap_err().field().unwrap();
        let base = "name = \"v\"\nbody = \"frd\"\n[topics]\ninput = \"velocity_command\"\nvelocity_command = \"c\"\n";
        assert_eq!(field(&format!("{base}dvl = \"d\"\n")), "profile.dvl");
        assert_eq!(field(&format!("{base}dvl = \"d\"\n[dvl]\nrotation = [[1,0,0],[0,1,0],[0,0,-1]]\n")), "profile.dvl.rotation");
        assert_eq!(field(&format!("{base}dvl = \"d\"\n[dvl]\nrotation = [[1,0,0],[0,1,0],[0,0,1]]\nlever_arm = [0, 0, 250]\n")), "profile.dvl.lever_arm");
        assert_eq!(field(&format!("{base}dvl = \"d\"\n[dvl]\nrotation = [[1,0,0],[0,1,0],[0,0,1]]\nlever_arm = [0, 0]\n")), "profile");
        assert_eq!(field(&format!("{base}ranges = [\"a\", \"b\"]\n[[beams]]\ntilt_deg = 10.0\nazimuth_deg = 0.0\n")), "profile.beams");
        assert_eq!(field(&format!("{base}ranges = [\"a\"]\n[[beams]]\ndirection = [0, 0, -1]\n")), "profile.beams[0]");
        assert_eq!(field(&format!("{base}ranges = [\"a\"]\n[[beams]]\ntilt_deg = 10.0\n")), "profile.beams[0]");
        assert_eq!(field("name = \"v\"\nbody = \"sideways\"\n"), "profile");
        let e = resolve_profile("bluerov").unwrap_err();
        assert!(e.to_string().contains("desistek_saga") && e.to_string().contains("`bluerov` is neither a built-in profile"), "{e}");
        assert_eq!(e.field().as_deref(), Some("profile"));
    }
}
