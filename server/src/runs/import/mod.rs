//! Import of recordings into runs: ROS1 bags (chunked; uncompressed, bz2 or lz4 chunks), MCAP
//! files (ROS2: `cdr` messages with `ros2msg` schemas, or ROS 1 inside MCAP; chunks none, lz4 or
//! zstd) and ROS 2 sqlite3 storage files (`.db3` with their message definitions, [`db3`]).
//!
//! [`import`] reads a bag ([`bag`]), decodes every message the topic mapping needs from the
//! definitions stored in the bag's connection records ([`msgdef`], [`wire`]: no message layout is
//! hard-coded), converts frames ([`frames`]) and assembles a [`Run`] plus an [`ImportReport`].
//! It is all or nothing: any error returns an [`ImportError`] and no run.
//!
//! ## Topic roles and the vehicle profile
//!
//! Which topic plays which role and how the sensors are mounted come from a vehicle profile
//! ([`vehicle`], `docs/vehicle-profiles.md`): the built-in default is UUV Simulator's Desistek SAGA
//! (`server/profiles/desistek_saga.toml`, namespace `/desistek_saga`), whose topics are:
//!
//! | role | default topic | fields used |
//! |---|---|---|
//! | inputs, velocity command | `cmd_vel` | `linear.{x,y,z}`, `angular.{x,y,z}` (or `twist.…`) |
//! | inputs, thruster command | `thrusters/{0,1,2}/input` | `data` |
//! | DVL velocity | `dvl` | `velocity.{x,y,z}`, `velocity_covariance[0]` (−1 = invalid) |
//! | beam ranges | `dvl_sonar{0..3}` | `range`, `min_range`, `max_range` |
//! | attitude | `imu` | `orientation.{x,y,z,w}` |
//! | ground truth pose | `pose_gt` | `pose.pose.position`, `pose.pose.orientation` (or `pose.…`) |
//! | water current | `/hydrodynamics/current_velocity` | `twist.linear` (or `linear`, `vector`) |
//!
//! Relative topic names are resolved under `topics.namespace`; absolute names are used as is.
//! A role whose topic is not in the recording is an error naming it unless the role is listed in
//! `topics.optional`; the report's `roles` says what became of each.
//!
//! ## Frames
//!
//! The source world frame is read from the data (`auto`): the ground-truth pose's
//! `header.frame_id` (`world` → ENU, Gazebo; `world_ned` / `*_ned` → NED), else the current's.
//! The run is written in `frame` (NED by default, with an FRD body, as [`crate::runs::model`]
//! documents; `enu` keeps REP-103 ENU with an FLU body). See [`frames`] for the matrices. The
//! DVL's own frame is mapped to the FRD body by the profile's DVL rotation (`sensors.dvl_to_body`,
//! [`frames::SAGA_DVL_TO_FRD`] for the built-in profile), and the profile's beam directions become
//! the run's `beam_directions` (in the run's body frame). A DVL with a lever arm r
//! (`sensors.dvl_lever_arm`, FRD) has its velocity moved to the body origin,
//! `v = R·v_dvl − ω × r`, with the body rate ω of the attitude topic's `angular_velocity`
//! interpolated to the DVL's times (`BodyRates`; `docs/vehicle-profiles.md`).
//!
//! ## Times
//!
//! Run times are seconds since the earliest record time in the bag (reported as
//! `start_time`). By default every stream uses the record (receive) time, the one clock all
//! topics share: in the UUV Simulator bags the header stamps of `dvl`, `imu` and `pose_gt` equal
//! the record time (±10 ms), while the `dvl_sonar*` stamps lag it by one sensor period (0.15 s),
//! so mixing stamps would shift the ranges against the other streams; moreover the DVL's own beam
//! ranges, stamped at their record time, equal the `dvl_sonar0` range recorded 0.11 s earlier, so
//! the sonar's record time is the closer of the two to the DVL's clock. `time: "header"` uses
//! header stamps where messages have them. The report gives each topic's mean record − stamp lag.
//!
//! ## Missing and invalid values
//!
//! Non-finite values, ranges outside `(0, max_range]` or below `min_range`, DVL samples whose
//! covariance marks them invalid or whose speed exceeds `limits.max_speed`, and quaternions whose
//! norm is off by more than `limits.quaternion_norm_tolerance` become `null` (never a number);
//! the report counts each kind per column. Samples at a time already seen on a stream are
//! dropped and counted.
//!
//! MCAP channels whose encoding is not `cdr` + `ros2msg` (protobuf, JSON, `ros2idl`) are listed
//! in the report and fail only when a role needs them. ROS2 has no md5sums.

pub mod bag;
pub mod db3;
pub mod error;
pub mod frames;
pub mod mcap;
pub mod msgdef;
pub mod tum;
pub mod vehicle;
pub mod wire;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use error::ImportError;

use crate::runs::model::{Frame, GroundTruth, InputKind, Run, Stream};
use bag::{BagConnection, MessageEncoding, RawBag};
use frames::Mat3;
use msgdef::{Dialect, Schema};
use vehicle::{LoadedProfile, Role, SensorGeometry};
use wire::Value;

/// The MCAP magic bytes.
pub const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// File format of the recording.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Detect from the magic bytes.
    #[default]
    Auto,
    /// ROS1 bag, `#ROSBAG V2.0`.
    #[serde(rename = "rosbag", alias = "ros1", alias = "bag")]
    RosBag,
    /// MCAP (ROS2, CDR messages with `ros2msg` schemas).
    Mcap,
    /// ROS 2 sqlite3 storage (`.db3`) with its message definitions.
    #[serde(alias = "db3")]
    Sqlite3,
}

impl Format {
    /// The name options use.
    pub fn name(self) -> &'static str {
        match self {
            Format::Auto => "auto",
            Format::RosBag => "rosbag",
            Format::Mcap => "mcap",
            Format::Sqlite3 => "sqlite3",
        }
    }
}

/// Which clock the run's times come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSource {
    /// The bag's record (receive) time of each message: one clock for all topics.
    #[default]
    Record,
    /// `header.stamp` where the message has a header (record time otherwise).
    Header,
}

/// The world frame of the source data.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceFrame {
    /// From the ground truth's (or current's) `header.frame_id`; ENU (REP-103) when neither.
    #[default]
    Auto,
    /// ENU world, FLU body (Gazebo `world`, `base_link`).
    Enu,
    /// NED world, FRD body (`world_ned`, `base_link_ned`).
    Ned,
}

/// Which velocity-command columns to keep.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputColumns {
    /// All six: surge, sway, heave, roll_rate, pitch_rate, yaw_rate.
    #[default]
    All,
    /// Those not zero at every sample.
    Nonzero,
    /// These, by name, in this order.
    Named(Vec<String>),
}

/// Velocity-command column names (body frame of the run).
pub const VELOCITY_COMMAND_COLUMNS: [&str; 6] = ["surge", "sway", "heave", "roll_rate", "pitch_rate", "yaw_rate"];

fn builtin_topics() -> &'static TopicMapping {
    &vehicle::default_profile().topics
}
fn default_namespace() -> String {
    builtin_topics().namespace.clone()
}
fn default_cmd_vel() -> Option<String> {
    builtin_topics().velocity_command.clone()
}
fn default_thrusters() -> Vec<String> {
    builtin_topics().thruster_commands.clone()
}
fn default_dvl() -> Option<String> {
    builtin_topics().dvl.clone()
}
fn default_ranges() -> Vec<String> {
    builtin_topics().ranges.clone()
}
fn default_imu() -> Option<String> {
    builtin_topics().attitude.clone()
}
fn default_pose_gt() -> Option<String> {
    builtin_topics().ground_truth.clone()
}
fn default_current() -> Option<String> {
    builtin_topics().current.clone()
}
fn default_input() -> InputKind {
    builtin_topics().input
}
fn default_optional() -> Vec<Role> {
    builtin_topics().optional.clone()
}
fn default_profile_name() -> String {
    vehicle::DEFAULT_PROFILE.to_string()
}

/// Which topic plays which role. `null` (or an empty list) leaves a role out; a role that is
/// set must be in the recording unless it is listed in `optional`. The defaults are the built-in
/// profile's ([`vehicle`], `server/profiles/desistek_saga.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicMapping {
    /// Namespace for relative topic names.
    #[serde(default = "default_namespace")]
    pub namespace: String,
    /// What the run's `inputs` hold.
    #[serde(default = "default_input")]
    pub input: InputKind,
    /// Velocity command topic (`geometry_msgs/Twist` or `TwistStamped`), body frame of the source.
    #[serde(default = "default_cmd_vel")]
    pub velocity_command: Option<String>,
    /// Velocity-command columns to keep.
    #[serde(default)]
    pub input_columns: InputColumns,
    /// Thruster command topics (a `data` field each), one column per topic.
    #[serde(default = "default_thrusters")]
    pub thruster_commands: Vec<String>,
    /// DVL topic (a `velocity` vector in the DVL's frame).
    #[serde(default = "default_dvl")]
    pub dvl: Option<String>,
    /// Beam range topics (`sensor_msgs/Range`), one column each (`beam0`, `beam1`, ...).
    #[serde(default = "default_ranges")]
    pub ranges: Vec<String>,
    /// Attitude topic (an `orientation` quaternion, e.g. `sensor_msgs/Imu`).
    #[serde(default = "default_imu")]
    pub attitude: Option<String>,
    /// Ground-truth pose (`nav_msgs/Odometry` or `geometry_msgs/PoseStamped`), optional.
    #[serde(default = "default_pose_gt")]
    pub ground_truth: Option<String>,
    /// Water current (`geometry_msgs/TwistStamped`, world frame).
    #[serde(default = "default_current")]
    pub current: Option<String>,
    /// Roles that may be absent from the recording (an absent role that is not listed here is an
    /// error naming it).
    #[serde(default = "default_optional")]
    pub optional: Vec<Role>,
}

impl Default for TopicMapping {
    fn default() -> Self {
        builtin_topics().clone()
    }
}

fn default_max_speed() -> f64 {
    10.0
}
fn default_quat_tol() -> f64 {
    0.05
}

/// Plausibility limits for flagging values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// DVL speeds above this (m/s) are flagged out of range.
    #[serde(default = "default_max_speed")]
    pub max_speed: f64,
    /// Quaternions with | |q| − 1 | above this are flagged.
    #[serde(default = "default_quat_tol")]
    pub quaternion_norm_tolerance: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_speed: default_max_speed(),
            quaternion_norm_tolerance: default_quat_tol(),
        }
    }
}

/// How to import a recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportOptions {
    /// The run's name (default: `imported bag`).
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub format: Format,
    /// The vehicle profile the topics and sensors came from (its name; reported).
    #[serde(default = "default_profile_name")]
    pub profile: String,
    #[serde(default)]
    pub topics: TopicMapping,
    /// How the sensors are mounted (FRD body frame).
    #[serde(default)]
    pub sensors: SensorGeometry,
    /// The run's world frame.
    #[serde(default)]
    pub frame: Frame,
    /// The source's world frame.
    #[serde(default)]
    pub source_frame: SourceFrame,
    #[serde(default)]
    pub time: TimeSource,
    #[serde(default)]
    pub limits: Limits,
    /// Seabed identifier to store with the run.
    #[serde(default)]
    pub seabed_id: Option<String>,
    /// The recording's beam ranges are noise-free (a simulator without range noise, like the
    /// UUV Simulator runs in `../shared/data/thesis-runs`): also store them as
    /// `ground_truth.ranges`, so that measurement noise added later can be scored against them.
    /// Default false: a recorded range is a measurement, not the truth.
    #[serde(default)]
    pub ranges_noise_free: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        let p = vehicle::default_profile();
        ImportOptions {
            name: None,
            format: Format::default(),
            profile: p.name.clone(),
            topics: p.topics.clone(),
            sensors: p.sensors.clone(),
            frame: Frame::default(),
            source_frame: SourceFrame::default(),
            time: TimeSource::default(),
            limits: Limits::default(),
            seabed_id: None,
            ranges_noise_free: false,
        }
    }
}

impl ImportOptions {
    /// Use vehicle profile `p` (its topics and sensor geometry), replacing the present ones.
    pub fn apply_profile(&mut self, p: &LoadedProfile) {
        self.profile = p.name.clone();
        self.topics = p.topics.clone();
        self.sensors = p.sensors.clone();
    }

    /// Apply the `key=value` overrides in `pairs`: `profile` first (it replaces the topics and
    /// sensors), then the others in order.
    pub fn apply_overrides<'a>(&mut self, pairs: impl IntoIterator<Item = (&'a str, &'a str)>) -> Result<(), ImportError> {
        let (profile, rest): (Vec<_>, Vec<_>) = pairs.into_iter().partition(|(k, _)| *k == "profile");
        if profile.len() > 1 {
            return Err(opt_err("profile", "given more than once"));
        }
        for (k, v) in profile.into_iter().chain(rest) {
            self.apply_override(k, v)?;
        }
        Ok(())
    }

    /// Apply one `key=value` override, as query parameters (`POST /runs/import?dvl=/rov/dvl`) or
    /// client flags give them. Keys: `profile` (a built-in profile's name or a profile document,
    /// TOML or JSON: replaces the topics and sensors), `name`, `format`, `frame`, `source_frame`,
    /// `time`, `seabed_id`, `ranges_noise_free` (`true` / `false`), `namespace`, `input`,
    /// `input_columns` (`all`, `nonzero` or a comma list), `velocity_command`,
    /// `thruster_commands` and `ranges` (comma lists), `dvl`, `attitude`, `ground_truth`,
    /// `current`, `optional` (a comma list of roles that may be absent), `dvl_to_body` (a 3×3
    /// rotation DVL → FRD body as JSON rows), `dvl_lever_arm` (the DVL's position in the FRD
    /// body, metres, as JSON `[x, y, z]`). An empty value or `none` leaves a role out.
    /// Changing the number of `ranges` topics drops the profile's beam directions (they belong
    /// to its topics); give a profile with `[[beams]]` for the new ones.
    pub fn apply_override(&mut self, key: &str, value: &str) -> Result<(), ImportError> {
        let v = value.trim();
        let off = v.is_empty() || v == "none" || v == "null";
        let topic = || if off { None } else { Some(v.to_string()) };
        let list = || {
            if off {
                Vec::new()
            } else {
                v.split(',')
                    .map(|s| s.trim().to_string())
                    .filter(|s| !s.is_empty())
                    .collect()
            }
        };
        fn parse<T: serde::de::DeserializeOwned>(field: &str, v: &str) -> Result<T, ImportError> {
            serde_json::from_value(serde_json::Value::String(v.to_string())).map_err(|e| opt_err(field, e.to_string()))
        }
        let mut next = self.clone();
        let t = &mut next.topics;
        match key {
            "name" => next.name = (!off).then(|| v.to_string()),
            "format" => next.format = parse("format", v)?,
            "frame" => next.frame = parse("frame", v)?,
            "source_frame" => next.source_frame = parse("source_frame", v)?,
            "time" => next.time = parse("time", v)?,
            "seabed_id" => next.seabed_id = (!off).then(|| v.to_string()),
            "ranges_noise_free" => {
                next.ranges_noise_free = match v {
                    "true" | "yes" | "1" => true,
                    "false" | "no" | "0" => false,
                    _ => return Err(opt_err("ranges_noise_free", format!("`{v}` is not true or false"))),
                }
            }
            "profile" => {
                let p = vehicle::resolve_profile(value)?;
                next.apply_profile(&p);
            }
            "optional" => {
                next.topics.optional = list()
                    .iter()
                    .map(|r| Role::parse(r).ok_or_else(|| opt_err("topics.optional", format!("`{r}` is not a role (one of {})", Role::ALL.map(Role::name).join(", ")))))
                    .collect::<Result<_, _>>()?
            }
            "dvl_to_body" => {
                next.sensors.dvl_to_body = serde_json::from_str(v).map_err(|e| opt_err("sensors.dvl_to_body", format!("expected a 3×3 rotation as JSON rows, e.g. [[1,0,0],[0,1,0],[0,0,1]]: {e}")))?
            }
            "dvl_lever_arm" => {
                next.sensors.dvl_lever_arm = serde_json::from_str(v).map_err(|e| opt_err("sensors.dvl_lever_arm", format!("expected the DVL's position in the FRD body, metres, as JSON, e.g. [0.4,0,0.2]: {e}")))?
            }
            "namespace" => t.namespace = v.to_string(),
            "input" => t.input = parse("topics.input", v)?,
            "input_columns" => {
                t.input_columns = match v {
                    "all" => InputColumns::All,
                    "nonzero" => InputColumns::Nonzero,
                    _ => InputColumns::Named(list()),
                }
            }
            "velocity_command" | "cmd_vel" => t.velocity_command = topic(),
            "thruster_commands" | "thrusters" => t.thruster_commands = list(),
            "dvl" => t.dvl = topic(),
            "ranges" => {
                t.ranges = list();
                if t.ranges.len() != next.sensors.beams.len() {
                    next.sensors.beams.clear();
                }
            }
            "attitude" | "imu" => t.attitude = topic(),
            "ground_truth" | "pose_gt" => t.ground_truth = topic(),
            "current" => t.current = topic(),
            _ => return Err(opt_err(key, "unknown import option")),
        }
        validate_options(&next)?;
        *self = next;
        Ok(())
    }
}

/// Whether a topic's declared md5sum matches the one computed from its stored definition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Md5Check {
    Ok,
    Mismatch,
    /// The definition could not be parsed (the topic was not needed).
    Unparsed,
    /// ROS2 / MCAP: there is no md5sum.
    NotApplicable,
}

/// One topic of the recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TopicReport {
    pub topic: String,
    pub type_name: String,
    pub messages: usize,
    /// Mean rate over the record times, Hz.
    pub rate_hz: Option<f64>,
    /// First and last record time, s (run clock).
    pub first_t: f64,
    pub last_t: f64,
    pub md5: Md5Check,
    /// The role it plays in the run, if any.
    pub role: Option<String>,
    /// Mean record time − `header.stamp`, s, for decoded topics with a header.
    pub header_lag_s: Option<f64>,
}

/// Values turned into `null` in one column, by reason.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ColumnFlags {
    pub column: String,
    pub non_finite: usize,
    pub out_of_range: usize,
    /// Marked invalid by the sensor (DVL covariance −1).
    pub invalid: usize,
    /// No sample of this column's topic near the stream's time (multi-topic streams).
    pub unmatched: usize,
}

/// One stream of the run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamReport {
    /// `inputs`, `ranges`, `ground_truth.position`, ...
    pub stream: String,
    pub topics: Vec<String>,
    pub samples: usize,
    pub rate_hz: Option<f64>,
    pub first_t: Option<f64>,
    pub last_t: Option<f64>,
    /// Samples dropped because their time was already on the stream.
    pub dropped_duplicate_times: usize,
    pub flagged: Vec<ColumnFlags>,
}

/// What the import found and did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImportReport {
    /// `ros1`, `mcap` or `ros2-sqlite3`.
    pub format: String,
    /// Chunk compressions seen.
    pub compression: Vec<String>,
    /// Absolute record time (s) of the run's t = 0.
    pub start_time: f64,
    /// Last − first record time, s.
    pub duration: f64,
    pub messages: usize,
    pub source_frame: Frame,
    /// Why that source frame.
    pub source_frame_evidence: String,
    pub frame: Frame,
    pub time: TimeSource,
    /// The vehicle profile's name.
    pub profile: String,
    /// Every role: its topics and what became of it.
    pub roles: Vec<RoleReport>,
    pub topics: Vec<TopicReport>,
    pub streams: Vec<StreamReport>,
    pub notes: Vec<String>,
}

/// What became of a role.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoleStatus {
    /// Its topics were decoded into the run.
    Imported,
    /// Optional, and its topic is not in the recording.
    AbsentOptional,
    /// An input role other than the one `topics.input` selects.
    NotUsed,
    /// No topic given for it.
    NotConfigured,
}

/// One role of the import.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoleReport {
    /// `velocity_command`, `thruster_commands`, `dvl`, `ranges`, `attitude`, `ground_truth`, `current`.
    pub role: String,
    /// Its topics, resolved under the namespace.
    pub topics: Vec<String>,
    pub status: RoleStatus,
    /// Listed in `topics.optional`.
    pub optional: bool,
    /// Messages decoded (all its topics).
    pub messages: usize,
    /// First and last record time of its topics, s (run clock).
    pub first_t: Option<f64>,
    pub last_t: Option<f64>,
}

/// A run and its import report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImportedRun {
    pub run: Run,
    pub report: ImportReport,
}

/// Largest recording a whole-file compressed input may expand to.
pub const MAX_DECOMPRESSED_BYTES: u64 = 4 << 30;

/// Whole-file compression, by magic bytes: zstd (`.mcap.zstd`, `.bag.zst`), bzip2 and LZ4
/// frames are decompressed (to at most [`MAX_DECOMPRESSED_BYTES`]); gzip is refused with what to
/// do. `None` for anything else (the container formats are told apart afterwards).
fn decompress_whole_file(bytes: &[u8]) -> Result<Option<(Vec<u8>, &'static str)>, ImportError> {
    use std::io::Read;
    let kind = if bytes.starts_with(&[0x28, 0xB5, 0x2F, 0xFD]) {
        "zstd"
    } else if bytes.starts_with(b"BZh") {
        "bzip2"
    } else if bytes.starts_with(&[0x04, 0x22, 0x4D, 0x18]) {
        "lz4"
    } else if bytes.starts_with(&[0x1F, 0x8B]) {
        return Err(ImportError::UnsupportedFormat {
            format: "gzip-compressed".into(),
            detail: "the whole file is gzip-compressed; decompress it first (`gunzip FILE`), or recompress with zstd, which is read directly".into(),
        });
    } else {
        return Ok(None);
    };
    let mut out = Vec::new();
    let limited = |r: &mut dyn Read, out: &mut Vec<u8>| r.take(MAX_DECOMPRESSED_BYTES + 1).read_to_end(out).map(|_| ());
    let read = match kind {
        "zstd" => zstd::stream::read::Decoder::new(bytes).and_then(|mut d| limited(&mut d, &mut out)),
        "bzip2" => limited(&mut bzip2::read::MultiBzDecoder::new(bytes), &mut out),
        _ => lz4::Decoder::new(bytes).and_then(|mut d| limited(&mut d, &mut out)),
    };
    read.map_err(|e| ImportError::Corrupt { what: format!("{kind}-compressed file"), offset: 0, detail: format!("cannot decompress: {e}") })?;
    if out.len() as u64 > MAX_DECOMPRESSED_BYTES {
        return Err(ImportError::UnsupportedFormat {
            format: format!("{kind}-compressed"),
            detail: format!("it expands to more than {} GiB; split the recording", MAX_DECOMPRESSED_BYTES >> 30),
        });
    }
    Ok(Some((out, kind)))
}

/// Import a recording. All or nothing: on any error no run is returned. A whole-file
/// compressed recording (zstd, bzip2, LZ4 frame) is decompressed first and said so in the
/// report's notes.
pub fn import(bytes: &[u8], options: &ImportOptions) -> Result<ImportedRun, ImportError> {
    match decompress_whole_file(bytes)? {
        Some((inner, kind)) => {
            let mut imported = import_container(&inner, options)?;
            imported.report.notes.insert(0, format!("the file was {kind}-compressed as a whole ({} → {} bytes) and decompressed first", bytes.len(), inner.len()));
            Ok(imported)
        }
        None => import_container(bytes, options),
    }
}

/// The SQLite database header: a ROS 2 bag's `sqlite3` storage file (`.db3`).
const SQLITE_MAGIC: &[u8] = b"SQLite format 3\0";

/// Import an uncompressed container: a ROS1 bag or an MCAP file.
fn import_container(bytes: &[u8], options: &ImportOptions) -> Result<ImportedRun, ImportError> {
    validate_options(options)?;
    if bytes.starts_with(SQLITE_MAGIC) {
        return match options.format {
            Format::Auto | Format::Sqlite3 => assemble(db3::read_db3(bytes, Some(&role_topics(options)))?, "ros2-sqlite3", options),
            _ => Err(ImportError::UnknownFormat { detail: format!("format `{}` was requested but the file is an SQLite database (a ROS 2 `.db3`)", options.format.name()) }),
        };
    }
    let detected = if bytes.starts_with(bag::ROSBAG_MAGIC) {
        Format::RosBag
    } else if bytes.starts_with(MCAP_MAGIC) {
        Format::Mcap
    } else {
        Format::Auto
    };
    let (raw, format) = match (options.format, detected) {
        (Format::Mcap, Format::Mcap) | (Format::Auto, Format::Mcap) => (mcap::read_mcap(bytes, Some(&role_topics(options)))?, "mcap"),
        (Format::RosBag, Format::RosBag) | (Format::Auto, Format::RosBag) => (bag::read_ros1(bytes, Some(&role_topics(options)))?, "ros1"),
        (Format::Mcap, _) => {
            return Err(ImportError::UnknownFormat {
                detail: "format `mcap` was requested but the file does not start with the MCAP magic".into(),
            })
        }
        (Format::RosBag, _) => {
            return Err(ImportError::UnknownFormat {
                detail: "format `rosbag` was requested but the file does not start with `#ROSBAG V2.0`".into(),
            })
        }
        (Format::Sqlite3, _) => {
            return Err(ImportError::UnknownFormat {
                detail: "format `sqlite3` was requested but the file is not an SQLite database".into(),
            })
        }
        _ => {
            let head: String = bytes
                .iter()
                .take(16)
                .map(|b| if b.is_ascii_graphic() { *b as char } else { '.' })
                .collect();
            return Err(ImportError::UnknownFormat {
                detail: format!("the file starts with `{head}`, neither `#ROSBAG V2.0`, the MCAP magic nor an SQLite database (a ROS 2 .db3)"),
            });
        }
    };
    assemble(raw, format, options)
}

/// The topics of every configured role, resolved under the namespace, without the leading `/`:
/// the only ones whose message bytes the readers keep.
fn role_topics(o: &ImportOptions) -> std::collections::BTreeSet<String> {
    let t = &o.topics;
    let singles = [&t.velocity_command, &t.dvl, &t.attitude, &t.ground_truth, &t.current];
    singles
        .into_iter()
        .flatten()
        .chain(&t.thruster_commands)
        .chain(&t.ranges)
        .map(|n| norm_topic(&resolve_topic(&t.namespace, n)).to_string())
        .collect()
}

fn opt_err(field: &str, reason: impl Into<String>) -> ImportError {
    ImportError::InvalidOption {
        field: field.to_string(),
        reason: reason.into(),
    }
}

fn validate_options(o: &ImportOptions) -> Result<(), ImportError> {
    if let Some(n) = &o.name {
        if n.trim().is_empty() {
            return Err(opt_err("name", "must not be empty when given"));
        }
    }
    let t = &o.topics;
    if !frames::is_rotation(&o.sensors.dvl_to_body, 1e-6) {
        return Err(opt_err(
            "sensors.dvl_to_body",
            "must be a proper rotation matrix (orthonormal rows, determinant +1)",
        ));
    }
    if let Some(reason) = vehicle::lever_arm_problem(o.sensors.dvl_lever_arm) {
        return Err(opt_err("sensors.dvl_lever_arm", reason));
    }
    if !o.sensors.beams.is_empty() && o.sensors.beams.len() != t.ranges.len() {
        return Err(opt_err(
            "sensors.beams",
            format!("has {} directions for {} `topics.ranges` topics (one per topic, in order, or none)", o.sensors.beams.len(), t.ranges.len()),
        ));
    }
    for (i, d) in o.sensors.beams.iter().enumerate() {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !n.is_finite() || (n - 1.0).abs() > 1e-6 || d[2] <= 0.0 {
            return Err(opt_err(&format!("sensors.beams[{i}]"), "must be a unit vector pointing below the body's horizontal plane (z > 0 in FRD)"));
        }
    }
    let check_topic = |field: &str, s: &str| -> Result<(), ImportError> {
        if s.trim().is_empty() || s.chars().any(|c| c.is_whitespace()) {
            Err(opt_err(field, format!("`{s}` is not a topic name")))
        } else {
            Ok(())
        }
    };
    for (f, v) in [
        ("topics.velocity_command", &t.velocity_command),
        ("topics.dvl", &t.dvl),
        ("topics.attitude", &t.attitude),
        ("topics.ground_truth", &t.ground_truth),
        ("topics.current", &t.current),
    ] {
        if let Some(s) = v {
            check_topic(f, s)?;
        }
    }
    for (i, s) in t.thruster_commands.iter().enumerate() {
        check_topic(&format!("topics.thruster_commands[{i}]"), s)?;
    }
    for (i, s) in t.ranges.iter().enumerate() {
        check_topic(&format!("topics.ranges[{i}]"), s)?;
    }
    match t.input {
        InputKind::VelocityCommand if t.velocity_command.is_none() => {
            return Err(opt_err(
                "topics.velocity_command",
                "is required when `topics.input` is `velocity_command`",
            ))
        }
        InputKind::ThrusterCommand if t.thruster_commands.is_empty() => {
            return Err(opt_err(
                "topics.thruster_commands",
                "is required when `topics.input` is `thruster_command`",
            ))
        }
        _ => {}
    }
    if let InputColumns::Named(cols) = &t.input_columns {
        if cols.is_empty() {
            return Err(opt_err("topics.input_columns.named", "must name at least one column"));
        }
        for (i, c) in cols.iter().enumerate() {
            if !VELOCITY_COMMAND_COLUMNS.contains(&c.as_str()) {
                return Err(opt_err(
                    &format!("topics.input_columns.named[{i}]"),
                    format!("`{c}` is not one of {VELOCITY_COMMAND_COLUMNS:?}"),
                ));
            }
        }
    }
    if !(o.limits.max_speed.is_finite() && o.limits.max_speed > 0.0) {
        return Err(opt_err("limits.max_speed", "must be a positive number of m/s"));
    }
    if !(o.limits.quaternion_norm_tolerance.is_finite() && o.limits.quaternion_norm_tolerance > 0.0) {
        return Err(opt_err("limits.quaternion_norm_tolerance", "must be a positive number"));
    }
    Ok(())
}

fn resolve_topic(namespace: &str, name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        let ns = namespace.trim_end_matches('/');
        if ns.is_empty() {
            format!("/{name}")
        } else if ns.starts_with('/') {
            format!("{ns}/{name}")
        } else {
            format!("/{ns}/{name}")
        }
    }
}

fn norm_topic(t: &str) -> &str {
    t.trim_start_matches('/')
}

/// Messages of one topic grouped with their connections' schemas.
struct Topic<'a> {
    name: String,
    type_name: String,
    conns: Vec<&'a BagConnection>,
    /// Indices into `RawBag::messages`, file order.
    messages: Vec<usize>,
}

struct Decoded {
    /// Record time, s (run clock).
    t_record: f64,
    /// Header stamp, s (run clock), if the message has one.
    t_header: Option<f64>,
    value: Value,
}

struct Ctx<'a> {
    raw: &'a RawBag,
    topics: BTreeMap<String, Topic<'a>>,
    schemas: BTreeMap<u32, Result<Schema, msgdef::DefinitionError>>,
    t0_ns: u64,
    options: &'a ImportOptions,
    roles: BTreeMap<String, String>,
    lags: BTreeMap<String, f64>,
    /// Optional roles whose topic is not in the recording, with the topic looked for.
    absent: Vec<(Role, String)>,
}

impl<'a> Ctx<'a> {
    fn find(&self, topic: &str) -> Option<&Topic<'a>> {
        self.topics.get(norm_topic(topic))
    }

    fn available(&self) -> String {
        self.topics
            .values()
            .map(|t| t.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Decode every message of topic `name` for `role` (`label` in messages); `Ok(None)` when
    /// the topic is absent and the role is optional (`topics.optional`), an error naming the
    /// role when it is absent and not optional.
    fn decode(&mut self, role: Role, label: &str, name: &str) -> Result<Option<Vec<Decoded>>, ImportError> {
        let topic_name = resolve_topic(&self.options.topics.namespace, name);
        let Some(found) = self.find(&topic_name) else {
            if !self.options.topics.optional.contains(&role) {
                return Err(ImportError::MissingTopic {
                    role: label.into(),
                    key: role.name().into(),
                    topic: topic_name,
                    available: self.available(),
                });
            }
            self.absent.push((role, topic_name));
            return Ok(None);
        };
        let role = label;
        let (tname, ttype, indices) = (found.name.clone(), found.type_name.clone(), found.messages.clone());
        let conn_types: Vec<(u32, String, bool)> = found
            .conns
            .iter()
            .map(|c| (c.id, c.type_name.clone(), c.encoding == MessageEncoding::Cdr))
            .collect();
        let mut out = Vec::with_capacity(indices.len());
        let mut lag_sum = 0.0;
        let mut lag_n = 0usize;
        for (k, &mi) in indices.iter().enumerate() {
            let m = &self.raw.messages[mi];
            let schema = match self.schemas.get(&m.conn) {
                Some(Ok(s)) => s,
                Some(Err(e)) => {
                    let conn = conn_types
                        .iter()
                        .find(|c| c.0 == m.conn)
                        .map(|c| c.1.clone())
                        .unwrap_or_default();
                    return Err(if e.unknown_type {
                        ImportError::UnknownType {
                            topic: tname,
                            type_name: conn,
                            detail: e.to_string(),
                        }
                    } else {
                        ImportError::Definition {
                            topic: tname,
                            type_name: conn,
                            detail: e.to_string(),
                        }
                    });
                }
                None => {
                    return Err(ImportError::UnknownType {
                        topic: tname,
                        type_name: ttype,
                        detail: "no connection record".into(),
                    })
                }
            };
            let cdr = conn_types.iter().any(|c| c.0 == m.conn && c.2);
            let decoded = if cdr {
                wire::decode_cdr(schema, &m.data)
            } else {
                wire::decode(schema, &m.data)
            };
            let value = decoded.map_err(|e| ImportError::Decode {
                topic: tname.clone(),
                index: k,
                chunk_offset: m.chunk_offset,
                detail: format!("type `{}`: {e}", schema.root_type().name),
            })?;
            let t_record = (m.time_ns - self.t0_ns) as f64 * 1e-9;
            // ROS1 `time`, or ROS2 builtin_interfaces/Time {sec, nanosec}.
            let stamp_ns = match value.get("header.stamp") {
                Some(Value::Time { sec, nsec }) => Some(*sec as i128 * 1_000_000_000 + *nsec as i128),
                Some(v @ Value::Message(_)) => match (v.f64_at("sec"), v.f64_at("nanosec")) {
                    (Some(s), Some(n)) => Some(s as i128 * 1_000_000_000 + n as i128),
                    _ => None,
                },
                _ => None,
            };
            let t_header = stamp_ns.map(|ns| (ns - self.t0_ns as i128) as f64 * 1e-9);
            if let Some(th) = t_header {
                lag_sum += t_record - th;
                lag_n += 1;
            }
            out.push(Decoded {
                t_record,
                t_header,
                value,
            });
        }
        if lag_n > 0 {
            self.lags.insert(tname.clone(), lag_sum / lag_n as f64);
        }
        self.roles.insert(tname, role.to_string());
        Ok(Some(out))
    }

    fn time_of(&self, d: &Decoded) -> f64 {
        match self.options.time {
            TimeSource::Record => d.t_record,
            TimeSource::Header => d.t_header.unwrap_or(d.t_record),
        }
    }

    fn topic_name(&self, name: &str) -> String {
        let n = resolve_topic(&self.options.topics.namespace, name);
        self.find(&n).map(|t| t.name.clone()).unwrap_or(n)
    }
}

fn missing_field(role: &str, topic: &str, v: &Value, field: &str) -> ImportError {
    let ty = v.as_message().map(|m| m.type_name.to_string()).unwrap_or_default();
    let fields = v.as_message().map(|m| m.field_names().join(", ")).unwrap_or_default();
    ImportError::MissingField {
        role: role.into(),
        topic: topic.into(),
        type_name: ty,
        field: field.into(),
        detail: format!("is not a field of the message (it has: {fields})"),
    }
}

/// The first of `candidates` that is a message with numeric `x, y, z` (`w` too when `quat`).
fn pick_vector(v: &Value, candidates: &[&str], quat: bool) -> Option<String> {
    candidates
        .iter()
        .find(|p| {
            let keys: &[&str] = if quat { &["x", "y", "z", "w"] } else { &["x", "y", "z"] };
            keys.iter().all(|k| {
                v.f64_at(&if p.is_empty() {
                    k.to_string()
                } else {
                    format!("{p}.{k}")
                })
                .is_some()
            })
        })
        .map(|s| s.to_string())
}

fn vec_at(v: &Value, path: &str, keys: &[&str]) -> Vec<f64> {
    keys.iter()
        .map(|k| v.f64_at(&format!("{path}.{k}")).unwrap_or(f64::NAN))
        .collect()
}

/// A stream under construction with its flag counts.
struct Builder {
    name: String,
    topics: Vec<String>,
    columns: Vec<String>,
    t: Vec<f64>,
    rows: Vec<Vec<Option<f64>>>,
    flags: Vec<ColumnFlags>,
    dropped: usize,
}

impl Builder {
    fn new(name: &str, topics: Vec<String>, columns: &[&str]) -> Builder {
        Builder {
            name: name.into(),
            topics,
            columns: columns.iter().map(|c| c.to_string()).collect(),
            t: Vec::new(),
            rows: Vec::new(),
            flags: columns
                .iter()
                .map(|c| ColumnFlags {
                    column: c.to_string(),
                    ..Default::default()
                })
                .collect(),
            dropped: 0,
        }
    }

    /// Sort by time, drop repeated times (first kept), and build the stream + its report.
    fn finish(mut self) -> (Stream, StreamReport) {
        let mut idx: Vec<usize> = (0..self.t.len()).collect();
        idx.sort_by(|&a, &b| self.t[a].total_cmp(&self.t[b]));
        let mut t = Vec::with_capacity(idx.len());
        let mut rows = Vec::with_capacity(idx.len());
        for i in idx {
            // Times are finite (record times or header stamps), sorted: a repeat is `<=`.
            if let Some(&last) = t.last() {
                if self.t[i] <= last {
                    self.dropped += 1;
                    continue;
                }
            }
            t.push(self.t[i]);
            rows.push(std::mem::take(&mut self.rows[i]));
        }
        let report = StreamReport {
            stream: self.name.clone(),
            topics: self.topics.clone(),
            samples: t.len(),
            rate_hz: rate(&t),
            first_t: t.first().copied(),
            last_t: t.last().copied(),
            dropped_duplicate_times: self.dropped,
            flagged: self.flags,
        };
        (
            Stream {
                columns: self.columns,
                t,
                values: rows,
            },
            report,
        )
    }
}

fn rate(t: &[f64]) -> Option<f64> {
    if t.len() < 2 {
        return None;
    }
    let span = t[t.len() - 1] - t[0];
    (span > 0.0).then(|| (t.len() - 1) as f64 / span)
}

/// A finite value or `None`, counting non-finite ones.
fn finite(x: f64, flags: &mut ColumnFlags) -> Option<f64> {
    if x.is_finite() {
        Some(x)
    } else {
        flags.non_finite += 1;
        None
    }
}

/// Samples of one topic at one time each, for multi-topic streams.
type Series = Vec<(f64, Option<f64>, Reason)>;

#[derive(Clone, Copy, PartialEq, Eq)]
enum Reason {
    Ok,
    NonFinite,
    OutOfRange,
}

/// Median sample spacing.
fn median_period(t: &[f64]) -> Option<f64> {
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0.0).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

/// Align several single-column topics on the first topic's times: each other topic contributes
/// its nearest sample within half its median period, else `null` (counted as unmatched).
fn align(b: &mut Builder, series: Vec<Series>) {
    let mut series: Vec<Series> = series
        .into_iter()
        .map(|mut s| {
            s.sort_by(|a, b| a.0.total_cmp(&b.0));
            s
        })
        .collect();
    let base = std::mem::take(&mut series[0]);
    let others: Vec<(Vec<f64>, f64, &Series)> = series[1..]
        .iter()
        .map(|s| {
            let t: Vec<f64> = s.iter().map(|x| x.0).collect();
            let half = median_period(&t).unwrap_or(0.0) * 0.5;
            (t, half, s)
        })
        .collect();
    let count = |f: &mut ColumnFlags, r: Reason| match r {
        Reason::NonFinite => f.non_finite += 1,
        Reason::OutOfRange => f.out_of_range += 1,
        Reason::Ok => {}
    };
    for (tb, vb, rb) in base {
        let mut row = vec![vb];
        count(&mut b.flags[0], rb);
        for (j, (t, half, s)) in others.iter().enumerate() {
            let i = t.partition_point(|&x| x < tb);
            let mut best: Option<usize> = None;
            for c in [i.wrapping_sub(1), i] {
                if c < t.len()
                    && (t[c] - tb).abs() <= *half + 1e-9
                    && best.is_none_or(|bi| (t[c] - tb).abs() < (t[bi] - tb).abs())
                {
                    best = Some(c);
                }
            }
            match best {
                Some(c) => {
                    row.push(s[c].1);
                    count(&mut b.flags[j + 1], s[c].2);
                }
                None => {
                    row.push(None);
                    b.flags[j + 1].unmatched += 1;
                }
            }
        }
        b.t.push(tb);
        b.rows.push(row);
    }
}

/// Index the recording's topics: each topic's connections and messages (file order), and each
/// connection's parsed schema.
fn index_topics(raw: &RawBag) -> Result<(BTreeMap<String, Topic<'_>>, BTreeMap<u32, Result<Schema, msgdef::DefinitionError>>), ImportError> {
    let mut topics: BTreeMap<String, Topic<'_>> = BTreeMap::new();
    let mut schemas = BTreeMap::new();
    for c in &raw.connections {
        let schema = match &c.encoding {
            MessageEncoding::Ros1 => Schema::from_definition(&c.type_name, &c.definition),
            MessageEncoding::Cdr => Schema::from_definition_in(&c.type_name, &c.definition, Dialect::Ros2),
            MessageEncoding::Unsupported(why) => Err(msgdef::DefinitionError {
                type_name: c.type_name.clone(),
                line: None,
                reason: format!("cannot be decoded: {why}"),
                unknown_type: true,
            }),
        };
        schemas.insert(c.id, schema);
        let e = topics.entry(norm_topic(&c.topic).to_string()).or_insert_with(|| Topic {
            name: c.topic.clone(),
            type_name: c.type_name.clone(),
            conns: Vec::new(),
            messages: Vec::new(),
        });
        if e.type_name != c.type_name {
            return Err(ImportError::Corrupt {
                what: "connection records".into(),
                offset: 0,
                detail: format!("topic `{}` is recorded with two types, `{}` and `{}`", c.topic, e.type_name, c.type_name),
            });
        }
        e.conns.push(c);
    }
    let conn_topic: BTreeMap<u32, String> = raw.connections.iter().map(|c| (c.id, norm_topic(&c.topic).to_string())).collect();
    for (i, m) in raw.messages.iter().enumerate() {
        if let Some(t) = conn_topic.get(&m.conn).and_then(|k| topics.get_mut(k)) {
            t.messages.push(i);
        }
    }
    Ok((topics, schemas))
}

/// The source's world frame and why: as requested, else from the ground truth's (or the
/// current's) `header.frame_id`, else ENU (REP-103).
fn source_frame(requested: SourceFrame, gt: &Option<Vec<Decoded>>, current: &Option<Vec<Decoded>>) -> (Frame, String) {
    let frame_of = |d: &Option<Vec<Decoded>>| -> Option<String> {
        d.as_ref()
            .and_then(|v| v.first())
            .and_then(|m| m.value.get("header.frame_id"))
            .and_then(Value::as_str)
            .map(str::to_string)
    };
    match requested {
        SourceFrame::Enu => (Frame::Enu, "set by the request (`source_frame: enu`)".to_string()),
        SourceFrame::Ned => (Frame::Ned, "set by the request (`source_frame: ned`)".to_string()),
        SourceFrame::Auto => match frame_of(gt).map(|f| ("ground truth", f)).or_else(|| frame_of(current).map(|f| ("current", f))) {
            Some((what, f)) => {
                let ned = f.trim_start_matches('/').ends_with("ned");
                let why = if ned { "NED (REP-105 `*_ned`)" } else { "ENU (REP-103, Gazebo world)" };
                (if ned { Frame::Ned } else { Frame::Enu }, format!("the {what}'s header.frame_id is `{f}`: {why}"))
            }
            None => (Frame::Enu, "no ground truth or current with a frame_id: assumed ENU (REP-103 default)".to_string()),
        },
    }
}

/// The frame conversions from the source's conventions to the run's.
struct Conversions {
    /// Source world → run world.
    world: Mat3,
    /// Run body → source body (an involution, so also source → run).
    body: Mat3,
    /// DVL frame → run body.
    dvl_to_run: Mat3,
    /// FRD body → run body.
    frd_to_run: Mat3,
    /// The DVL's lever arm in the run's body frame, metres.
    dvl_lever_arm: [f64; 3],
    quaternion_norm_tolerance: f64,
}

impl Conversions {
    fn new(source: Frame, o: &ImportOptions) -> Conversions {
        let same = source == o.frame;
        let frd_to_run = if o.frame == Frame::Ned { frames::IDENTITY } else { frames::FLU_FRD };
        Conversions {
            world: if same { frames::IDENTITY } else { frames::ENU_NED },
            body: if same { frames::IDENTITY } else { frames::FLU_FRD },
            dvl_to_run: frames::mul(&frd_to_run, &o.sensors.dvl_to_body),
            dvl_lever_arm: frames::apply(&frd_to_run, o.sensors.dvl_lever_arm),
            frd_to_run,
            quaternion_norm_tolerance: o.limits.quaternion_norm_tolerance,
        }
    }

    /// The run's `[roll, pitch, yaw]` of a source body → source world quaternion.
    fn attitude_rpy(&self, q: [f64; 4]) -> [f64; 3] {
        let r = frames::quat_to_matrix(q);
        frames::euler_zyx(&frames::mul(&self.world, &frames::mul(&r, &self.body)))
    }

    /// `q` as a quaternion, or `None` with its columns flagged (non-finite, or a norm off by more
    /// than the tolerance).
    fn checked_quaternion(&self, q: &[f64], flags: &mut [ColumnFlags]) -> Option<[f64; 4]> {
        if q.iter().any(|x| !x.is_finite()) {
            flags.iter_mut().for_each(|f| f.non_finite += 1);
            return None;
        }
        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (n - 1.0).abs() > self.quaternion_norm_tolerance {
            flags.iter_mut().for_each(|f| f.out_of_range += 1);
            return None;
        }
        Some([q[0], q[1], q[2], q[3]])
    }

    /// Attitude rows of `msgs` at vector path `qp`.
    fn attitude_rows(&self, ctx: &Ctx<'_>, msgs: &[Decoded], qp: &str, b: &mut Builder) {
        for m in msgs {
            let q = vec_at(&m.value, qp, &["x", "y", "z", "w"]);
            let row = match self.checked_quaternion(&q, &mut b.flags) {
                Some(q) => self.attitude_rpy(q).iter().map(|&x| Some(x)).collect(),
                None => vec![None; 3],
            };
            b.t.push(ctx.time_of(m));
            b.rows.push(row);
        }
    }

    /// World-frame vector rows of `msgs` at path `vp` (positions, currents).
    fn world_rows(&self, ctx: &Ctx<'_>, msgs: &[Decoded], vp: &str, b: &mut Builder) {
        for m in msgs {
            let p = vec_at(&m.value, vp, &["x", "y", "z"]);
            let row = if p.iter().any(|x| !x.is_finite()) {
                b.flags.iter_mut().for_each(|f| f.non_finite += 1);
                vec![None; 3]
            } else {
                frames::apply(&self.world, [p[0], p[1], p[2]]).iter().map(|&x| Some(x)).collect()
            };
            b.t.push(ctx.time_of(m));
            b.rows.push(row);
        }
    }
}

/// The `inputs` stream from the velocity-command topic: the six body-frame columns, then the
/// ones `topics.input_columns` keeps.
fn velocity_command_inputs(ctx: &mut Ctx<'_>, conv: &Conversions) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let tm = &ctx.options.topics;
    let name = tm.velocity_command.clone().unwrap_or_default();
    let columns = tm.input_columns.clone();
    let label = "inputs (velocity command)";
    let Some(msgs) = ctx.decode(Role::VelocityCommand, label, &name)? else { return Ok(None) };
    let topic = ctx.topic_name(&name);
    let mut b = Builder::new("inputs", vec![topic.clone()], &VELOCITY_COMMAND_COLUMNS);
    if let Some(first) = msgs.first() {
        let lin = pick_vector(&first.value, &["linear", "twist.linear"], false).ok_or_else(|| missing_field(label, &topic, &first.value, "linear"))?;
        let ang = lin.replace("linear", "angular");
        for m in &msgs {
            let l = vec_at(&m.value, &lin, &["x", "y", "z"]);
            let a = vec_at(&m.value, &ang, &["x", "y", "z"]);
            let l = frames::apply(&conv.body, [l[0], l[1], l[2]]);
            let a = frames::apply(&conv.body, [a[0], a[1], a[2]]);
            let vals = [l[0], l[1], l[2], a[0], a[1], a[2]];
            let row = vals.iter().zip(b.flags.iter_mut()).map(|(&x, f)| finite(x, f)).collect();
            b.t.push(ctx.time_of(m));
            b.rows.push(row);
        }
    }
    let (mut s, mut r) = b.finish();
    let keep: Vec<usize> = match &columns {
        InputColumns::All => (0..6).collect(),
        InputColumns::Nonzero => (0..6).filter(|&j| s.values.iter().any(|row| row[j].is_some_and(|x| x != 0.0))).collect(),
        InputColumns::Named(names) => names.iter().filter_map(|n| VELOCITY_COMMAND_COLUMNS.iter().position(|c| c == n)).collect(),
    };
    if keep.is_empty() {
        return Err(ImportError::MissingField {
            role: label.into(),
            topic,
            type_name: "velocity command".into(),
            field: "linear/angular".into(),
            detail: "is zero in every column at every sample, so `input_columns: nonzero` keeps nothing".into(),
        });
    }
    s.columns = keep.iter().map(|&j| s.columns[j].clone()).collect();
    s.values = s.values.into_iter().map(|row| keep.iter().map(|&j| row[j]).collect()).collect();
    r.flagged = keep.iter().map(|&j| r.flagged[j].clone()).collect();
    Ok(Some((s, r)))
}

/// The `inputs` stream from the thruster-command topics, one column each, aligned in time.
fn thruster_inputs(ctx: &mut Ctx<'_>) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let label = "inputs (thruster command)";
    let mut series = Vec::new();
    let mut names = Vec::new();
    for name in ctx.options.topics.thruster_commands.clone() {
        let Some(msgs) = ctx.decode(Role::ThrusterCommands, label, &name)? else { return Ok(None) };
        let topic = ctx.topic_name(&name);
        if let Some(first) = msgs.first() {
            if first.value.f64_at("data").is_none() {
                return Err(missing_field(label, &topic, &first.value, "data"));
            }
        }
        series.push(
            msgs.iter()
                .map(|m| {
                    let x = m.value.f64_at("data").unwrap_or(f64::NAN);
                    if x.is_finite() { (ctx.time_of(m), Some(x), Reason::Ok) } else { (ctx.time_of(m), None, Reason::NonFinite) }
                })
                .collect(),
        );
        names.push(topic);
    }
    let cols: Vec<String> = (0..names.len()).map(|i| format!("thruster{i}")).collect();
    let cols_ref: Vec<&str> = cols.iter().map(String::as_str).collect();
    let mut b = Builder::new("inputs", names, &cols_ref);
    align(&mut b, series);
    Ok(Some(b.finish()))
}

/// The body's angular rate over time, from the attitude topic's `angular_velocity`
/// (`sensor_msgs/Imu`), in the run's body frame: what the DVL's lever-arm correction needs.
struct BodyRates {
    /// Sample times (the stream's clock), increasing, with their rates; non-finite samples left out.
    t: Vec<f64>,
    w: Vec<[f64; 3]>,
    /// How far outside `t`'s span a rate is still held (the median sample period).
    hold: f64,
}

impl BodyRates {
    /// The rates of the attitude messages `msgs` (topic `topic`), in the run's body frame. The
    /// IMU is taken to report in the source's body frame (REP-103 FLU for an ENU source, FRD for
    /// a NED one), the same frame the attitude's orientation is read in.
    fn new(ctx: &Ctx<'_>, conv: &Conversions, topic: &str, msgs: &[Decoded]) -> Result<BodyRates, ImportError> {
        let label = "attitude (body rate for the DVL lever arm)";
        let first = msgs.first().ok_or_else(|| opt_err("sensors.dvl_lever_arm", format!("needs the body's angular rate, but the attitude topic `{topic}` has no messages")))?;
        let wp = pick_vector(&first.value, &["angular_velocity"], false).ok_or_else(|| missing_field(label, topic, &first.value, "angular_velocity"))?;
        let mut samples: Vec<(f64, [f64; 3])> = msgs
            .iter()
            .filter_map(|m| {
                let w = vec_at(&m.value, &wp, &["x", "y", "z"]);
                w.iter().all(|x| x.is_finite()).then(|| (ctx.time_of(m), frames::apply(&conv.body, [w[0], w[1], w[2]])))
            })
            .collect();
        samples.sort_by(|a, b| a.0.total_cmp(&b.0));
        samples.dedup_by(|a, b| a.0 == b.0);
        if samples.is_empty() {
            return Err(missing_field(label, topic, &first.value, "angular_velocity (finite in at least one message)"));
        }
        let (t, w): (Vec<f64>, Vec<[f64; 3]>) = samples.into_iter().unzip();
        let hold = median_period(&t).unwrap_or(0.0);
        Ok(BodyRates { t, w, hold })
    }

    /// The rate at time `at`: linear between the samples around it, the first (last) sample's
    /// within one period before (after) the span, `None` further out.
    fn at(&self, at: f64) -> Option<[f64; 3]> {
        let (t, w) = (&self.t, &self.w);
        let n = t.len();
        if at <= t[0] {
            return (t[0] - at <= self.hold).then_some(w[0]);
        }
        if at >= t[n - 1] {
            return (at - t[n - 1] <= self.hold).then_some(w[n - 1]);
        }
        let k = t.partition_point(|&x| x <= at);
        let s = (at - t[k - 1]) / (t[k] - t[k - 1]);
        Some([0, 1, 2].map(|i| w[k - 1][i] + s * (w[k][i] - w[k - 1][i])))
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The attitude messages the DVL's lever-arm correction needs (decoded once, also for the
/// attitude stream); `None` when the lever arm is zero or there is no DVL.
fn lever_arm_attitude(ctx: &mut Ctx<'_>) -> Result<Option<Vec<Decoded>>, ImportError> {
    let o = ctx.options;
    let dvl_recorded = o.topics.dvl.as_ref().is_some_and(|d| ctx.find(&resolve_topic(&o.topics.namespace, d)).is_some());
    if o.sensors.dvl_lever_arm == [0.0; 3] || !dvl_recorded {
        return Ok(None);
    }
    let Some(name) = o.topics.attitude.clone() else {
        return Err(opt_err("sensors.dvl_lever_arm", "needs the body's angular rate: give the attitude topic (a sensor_msgs/Imu with angular_velocity, attitude=TOPIC), or a zero lever arm"));
    };
    match ctx.decode(Role::Attitude, "attitude", &name)? {
        Some(msgs) => Ok(Some(msgs)),
        None => Err(opt_err(
            "sensors.dvl_lever_arm",
            format!("needs the body's angular rate, but the attitude topic `{}` is not in the recording (it is optional, but the lever arm needs it)", resolve_topic(&o.topics.namespace, &name)),
        )),
    }
}

/// The `dvl_velocity` stream: the DVL's velocity rotated into the run's body frame, and, when
/// the DVL has a lever arm r, moved to the body origin: `v = R·v_dvl − ω × r` with the body rate
/// ω of `attitude` (interpolated to the DVL's times, [`BodyRates`]). Invalid (covariance −1),
/// non-finite and implausibly fast samples flagged, and with a lever arm the samples without
/// a body rate near them (`unmatched`).
fn dvl_velocity(ctx: &mut Ctx<'_>, conv: &Conversions, attitude: Option<&[Decoded]>) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let Some(name) = ctx.options.topics.dvl.clone() else { return Ok(None) };
    let max_speed = ctx.options.limits.max_speed;
    let rates = match (attitude, &ctx.options.topics.attitude) {
        (Some(msgs), Some(att)) => Some(BodyRates::new(ctx, conv, &ctx.topic_name(att), msgs)?),
        _ => None,
    };
    let Some(msgs) = ctx.decode(Role::Dvl, "DVL velocity", &name)? else { return Ok(None) };
    let topic = ctx.topic_name(&name);
    let mut b = Builder::new("dvl_velocity", vec![topic.clone()], &["u", "v", "w"]);
    if let Some(first) = msgs.first() {
        let vp = pick_vector(&first.value, &["velocity", "twist.twist.linear", "twist.linear"], false)
            .ok_or_else(|| missing_field("DVL velocity", &topic, &first.value, "velocity"))?;
        let cov = format!("{vp}_covariance[0]");
        for m in &msgs {
            let v = vec_at(&m.value, &vp, &["x", "y", "z"]);
            let mut row: Vec<Option<f64>> = vec![None; 3];
            if v.iter().any(|x| !x.is_finite()) {
                b.flags.iter_mut().for_each(|f| f.non_finite += 1);
            } else if m.value.f64_at(&cov).is_some_and(|c| c < 0.0) {
                b.flags.iter_mut().for_each(|f| f.invalid += 1);
            } else if (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() > max_speed {
                b.flags.iter_mut().for_each(|f| f.out_of_range += 1);
            } else {
                let at_sensor = frames::apply(&conv.dvl_to_run, [v[0], v[1], v[2]]);
                match rates.as_ref().map(|r| r.at(ctx.time_of(m))) {
                    None => row = at_sensor.map(Some).to_vec(),
                    Some(Some(w)) => {
                        let wr = cross(w, conv.dvl_lever_arm);
                        row = [0, 1, 2].map(|i| Some(at_sensor[i] - wr[i])).to_vec();
                    }
                    Some(None) => b.flags.iter_mut().for_each(|f| f.unmatched += 1),
                }
            }
            b.t.push(ctx.time_of(m));
            b.rows.push(row);
        }
    }
    Ok(Some(b.finish()))
}

/// The `ranges` stream: one column per beam topic (`beam0`, ...), aligned in time; ranges
/// outside `(0, max_range]` or below `min_range` flagged.
fn beam_ranges(ctx: &mut Ctx<'_>) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let topics = ctx.options.topics.ranges.clone();
    if topics.is_empty() {
        return Ok(None);
    }
    let mut series = Vec::new();
    let mut names = Vec::new();
    for name in &topics {
        let Some(msgs) = ctx.decode(Role::Ranges, "beam ranges", name)? else { return Ok(None) };
        let topic = ctx.topic_name(name);
        if let Some(first) = msgs.first() {
            if first.value.f64_at("range").is_none() {
                return Err(missing_field("beam ranges", &topic, &first.value, "range"));
            }
        }
        series.push(
            msgs.iter()
                .map(|m| {
                    let x = m.value.f64_at("range").unwrap_or(f64::NAN);
                    let lo = m.value.f64_at("min_range").filter(|v| v.is_finite()).unwrap_or(0.0);
                    let hi = m.value.f64_at("max_range").filter(|v| v.is_finite() && *v > 0.0).unwrap_or(f64::INFINITY);
                    let (v, why) = if !x.is_finite() {
                        (None, Reason::NonFinite)
                    } else if x <= 0.0 || x < lo || x > hi {
                        (None, Reason::OutOfRange)
                    } else {
                        (Some(x), Reason::Ok)
                    };
                    (ctx.time_of(m), v, why)
                })
                .collect(),
        );
        names.push(topic);
    }
    let cols: Vec<String> = (0..names.len()).map(|i| format!("beam{i}")).collect();
    let cols_ref: Vec<&str> = cols.iter().map(String::as_str).collect();
    let mut b = Builder::new("ranges", names, &cols_ref);
    align(&mut b, series);
    Ok(Some(b.finish()))
}

/// The `attitude` stream (`[roll, pitch, yaw]` in the run's frames) from the attitude topic's
/// orientation quaternion; `decoded` are its messages when already decoded.
fn attitude(ctx: &mut Ctx<'_>, conv: &Conversions, decoded: Option<Vec<Decoded>>) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let Some(name) = ctx.options.topics.attitude.clone() else { return Ok(None) };
    let msgs = match decoded {
        Some(m) => m,
        None => match ctx.decode(Role::Attitude, "attitude", &name)? {
            Some(m) => m,
            None => return Ok(None),
        },
    };
    let topic = ctx.topic_name(&name);
    let mut b = Builder::new("attitude", vec![topic.clone()], &["roll", "pitch", "yaw"]);
    if let Some(first) = msgs.first() {
        let qp = pick_vector(&first.value, &["orientation", "pose.pose.orientation", "pose.orientation"], true)
            .ok_or_else(|| missing_field("attitude", &topic, &first.value, "orientation"))?;
        conv.attitude_rows(ctx, &msgs, &qp, &mut b);
    }
    Ok(Some(b.finish()))
}

/// The ground-truth position and (when the messages carry one) attitude streams.
fn ground_truth_pose(ctx: &Ctx<'_>, name: &str, msgs: &[Decoded], conv: &Conversions, truth: &mut GroundTruth, reports: &mut Vec<StreamReport>) -> Result<(), ImportError> {
    let topic = ctx.topic_name(name);
    let Some(first) = msgs.first() else { return Ok(()) };
    let pp = pick_vector(&first.value, &["pose.pose.position", "pose.position", "position"], false)
        .ok_or_else(|| missing_field("ground truth", &topic, &first.value, "pose.pose.position"))?;
    let mut bp = Builder::new("ground_truth.position", vec![topic.clone()], &["x", "y", "z"]);
    conv.world_rows(ctx, msgs, &pp, &mut bp);
    let (s, r) = bp.finish();
    truth.position = Some(s);
    reports.push(r);
    if let Some(qp) = pick_vector(&first.value, &["pose.pose.orientation", "pose.orientation", "orientation"], true) {
        let mut ba = Builder::new("ground_truth.attitude", vec![topic], &["roll", "pitch", "yaw"]);
        conv.attitude_rows(ctx, msgs, &qp, &mut ba);
        let (s, r) = ba.finish();
        truth.attitude = Some(s);
        reports.push(r);
    }
    Ok(())
}

/// The water-current stream (world frame).
fn water_current(ctx: &Ctx<'_>, name: &str, msgs: &[Decoded], conv: &Conversions) -> Result<Option<(Stream, StreamReport)>, ImportError> {
    let topic = ctx.topic_name(name);
    let Some(first) = msgs.first() else { return Ok(None) };
    let cp = pick_vector(&first.value, &["twist.linear", "linear", "vector"], false).ok_or_else(|| missing_field("current", &topic, &first.value, "twist.linear"))?;
    let mut b = Builder::new("ground_truth.current", vec![topic], &["cx", "cy", "cz"]);
    conv.world_rows(ctx, msgs, &cp, &mut b);
    Ok(Some(b.finish()))
}

/// One report per topic of the recording (messages, rate, span, md5 check, role, header lag);
/// md5 mismatches are also noted.
fn topic_reports(ctx: &Ctx<'_>, notes: &mut Vec<String>) -> Vec<TopicReport> {
    let mut out = Vec::new();
    for t in ctx.topics.values() {
        let times: Vec<f64> = t.messages.iter().map(|&i| (ctx.raw.messages[i].time_ns - ctx.t0_ns) as f64 * 1e-9).collect();
        let mut md5 = Md5Check::Ok;
        for c in &t.conns {
            match ctx.schemas.get(&c.id) {
                // ROS2 has no md5sums; ROS 1 inside MCAP carries none either.
                Some(Ok(_)) if c.encoding != MessageEncoding::Ros1 || c.md5sum.is_empty() => md5 = Md5Check::NotApplicable,
                Some(Ok(s)) => {
                    if s.md5sum(s.root) != c.md5sum {
                        md5 = Md5Check::Mismatch;
                        notes.push(format!("topic `{}`: declared md5sum {} differs from the one computed from its stored definition ({})", t.name, c.md5sum, s.md5sum(s.root)));
                    }
                }
                _ => md5 = Md5Check::Unparsed,
            }
        }
        out.push(TopicReport {
            topic: t.name.clone(),
            type_name: t.type_name.clone(),
            messages: t.messages.len(),
            rate_hz: rate(&times),
            first_t: times.first().copied().unwrap_or(0.0),
            last_t: times.last().copied().unwrap_or(0.0),
            md5,
            role: ctx.roles.get(&t.name).cloned(),
            header_lag_s: ctx.lags.get(&t.name).copied(),
        });
    }
    out
}

/// Every role with its topics and what became of it.
fn role_reports(ctx: &Ctx<'_>, topics: &[TopicReport]) -> Vec<RoleReport> {
    let tm = &ctx.options.topics;
    Role::ALL
        .iter()
        .map(|&role| {
            let configured: Vec<String> = match role {
                Role::VelocityCommand => tm.velocity_command.iter().cloned().collect(),
                Role::ThrusterCommands => tm.thruster_commands.clone(),
                Role::Dvl => tm.dvl.iter().cloned().collect(),
                Role::Ranges => tm.ranges.clone(),
                Role::Attitude => tm.attitude.iter().cloned().collect(),
                Role::GroundTruth => tm.ground_truth.iter().cloned().collect(),
                Role::Current => tm.current.iter().cloned().collect(),
            };
            let unused_input = matches!((role, tm.input), (Role::VelocityCommand, InputKind::ThrusterCommand) | (Role::ThrusterCommands, InputKind::VelocityCommand));
            let resolved: Vec<String> = configured.iter().map(|n| ctx.topic_name(n)).collect();
            let found: Vec<&TopicReport> = topics.iter().filter(|t| resolved.contains(&t.topic) && t.role.is_some()).collect();
            let status = if configured.is_empty() {
                RoleStatus::NotConfigured
            } else if unused_input {
                RoleStatus::NotUsed
            } else if ctx.absent.iter().any(|(r, _)| *r == role) {
                RoleStatus::AbsentOptional
            } else {
                RoleStatus::Imported
            };
            let imported = status == RoleStatus::Imported;
            RoleReport {
                role: role.name().into(),
                topics: resolved,
                status,
                optional: tm.optional.contains(&role),
                messages: if imported { found.iter().map(|t| t.messages).sum() } else { 0 },
                first_t: imported.then(|| found.iter().map(|t| t.first_t).fold(f64::INFINITY, f64::min)).filter(|t| t.is_finite()),
                last_t: imported.then(|| found.iter().map(|t| t.last_t).fold(f64::NEG_INFINITY, f64::max)).filter(|t| t.is_finite()),
            }
        })
        .collect()
}

fn assemble(raw: RawBag, format: &str, options: &ImportOptions) -> Result<ImportedRun, ImportError> {
    if raw.messages.is_empty() {
        return Err(ImportError::Corrupt {
            what: "bag".into(),
            offset: 0,
            detail: "the bag holds no messages".into(),
        });
    }
    let (topics, schemas) = index_topics(&raw)?;
    let t0_ns = raw.messages.iter().map(|m| m.time_ns).min().unwrap_or(0);
    let t_end_ns = raw.messages.iter().map(|m| m.time_ns).max().unwrap_or(0);
    let mut ctx = Ctx {
        raw: &raw,
        topics,
        schemas,
        t0_ns,
        options,
        roles: BTreeMap::new(),
        lags: BTreeMap::new(),
        absent: Vec::new(),
    };
    let o = options;
    let tm = &o.topics;
    let mut notes = Vec::new();
    let mut reports = Vec::new();

    let gt = match &tm.ground_truth {
        Some(n) => ctx.decode(Role::GroundTruth, "ground truth", n)?,
        None => None,
    };
    let current = match &tm.current {
        Some(n) => ctx.decode(Role::Current, "current", n)?,
        None => None,
    };
    let (source, evidence) = source_frame(o.source_frame, &gt, &current);
    let conv = Conversions::new(source, o);

    let mut run = Run {
        name: o.name.clone().unwrap_or_else(|| "imported bag".into()),
        frame: o.frame,
        seabed_id: o.seabed_id.clone(),
        input_kind: Some(tm.input),
        ..Default::default()
    };
    let inputs = match tm.input {
        InputKind::VelocityCommand => velocity_command_inputs(&mut ctx, &conv)?,
        InputKind::ThrusterCommand => thruster_inputs(&mut ctx)?,
    };
    if let Some((s, r)) = inputs {
        run.inputs = Some(s);
        reports.push(r);
    }
    let lever_attitude = lever_arm_attitude(&mut ctx)?;
    if let Some((s, r)) = dvl_velocity(&mut ctx, &conv, lever_attitude.as_deref())? {
        run.dvl_velocity = Some(s);
        reports.push(r);
    }
    if let Some((s, r)) = beam_ranges(&mut ctx)? {
        run.ranges = Some(s);
        reports.push(r);
        if !o.sensors.beams.is_empty() {
            run.beam_directions = Some(o.sensors.beams.iter().map(|d| frames::apply(&conv.frd_to_run, *d)).collect());
        }
    }
    if let Some((s, r)) = attitude(&mut ctx, &conv, lever_attitude)? {
        run.attitude = Some(s);
        reports.push(r);
    }

    let mut truth = GroundTruth::default();
    if let (Some(name), Some(msgs)) = (&tm.ground_truth, &gt) {
        ground_truth_pose(&ctx, name, msgs, &conv, &mut truth, &mut reports)?;
    }
    if let (Some(name), Some(msgs)) = (&tm.current, &current) {
        if let Some((s, r)) = water_current(&ctx, name, msgs, &conv)? {
            truth.current = Some(s);
            reports.push(r);
        }
    }
    for (role, topic) in &ctx.absent {
        let what = match role {
            Role::GroundTruth => "no ground truth",
            Role::Current => "no water current",
            Role::Dvl => "no DVL velocity",
            Role::Ranges => "no beam ranges",
            Role::Attitude => "no attitude",
            Role::VelocityCommand | Role::ThrusterCommands => "no inputs",
        };
        notes.push(format!("{what}: topic `{topic}` is not in the recording (role `{}` is optional)", role.name()));
    }
    if o.ranges_noise_free {
        match &run.ranges {
            Some(r) => {
                truth.ranges = Some(r.clone());
                notes.push("ground_truth.ranges: the recorded ranges, declared noise-free (ranges_noise_free)".to_string());
            }
            None => notes.push("ranges_noise_free: the run has no ranges, so no ground-truth ranges".to_string()),
        }
    }
    if truth != GroundTruth::default() {
        run.ground_truth = Some(truth);
    }

    let topic_reports = topic_reports(&ctx, &mut notes);
    let roles = role_reports(&ctx, &topic_reports);
    run.description = Some(format!(
        "imported from {} with vehicle profile `{}`: {} messages on {} topics, {:.1} s; source frame {:?} ({evidence}); run frame {:?}",
        match format {
            "mcap" => "an MCAP file",
            "ros2-sqlite3" => "a ROS 2 sqlite3 storage file",
            _ => "a ROS1 bag",
        },
        o.profile,
        raw.messages.len(),
        topic_reports.len(),
        (t_end_ns - t0_ns) as f64 * 1e-9,
        source,
        o.frame
    ));
    run.validate().map_err(ImportError::InvalidRun)?;
    let report = ImportReport {
        format: format.into(),
        compression: raw.compression.clone(),
        start_time: t0_ns as f64 * 1e-9,
        duration: (t_end_ns - t0_ns) as f64 * 1e-9,
        messages: raw.messages.len(),
        source_frame: source,
        source_frame_evidence: evidence,
        frame: o.frame,
        time: o.time,
        profile: o.profile.clone(),
        roles,
        topics: topic_reports,
        streams: reports,
        notes,
    };
    Ok(ImportedRun { run, report })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_parse_with_defaults_and_reject_unknown_fields() {
        let o: ImportOptions = serde_json::from_str("{}").unwrap();
        assert_eq!(o, ImportOptions::default());
        assert_eq!(o.topics.ranges.len(), 4);
        let o: ImportOptions = serde_json::from_str(
            r#"{"topics": {"attitude": null, "input_columns": {"named": ["surge", "yaw_rate"]}}, "format": "rosbag"}"#,
        )
        .unwrap();
        assert_eq!(o.topics.attitude, None);
        assert_eq!(o.format, Format::RosBag);
        assert!(serde_json::from_str::<ImportOptions>(r#"{"topic": {}}"#).is_err());
        assert!(serde_json::from_str::<ImportOptions>(r#"{"topics": {"dvll": "x"}}"#).is_err());
    }

    #[test]
    fn invalid_options_name_the_field() {
        let mut o = ImportOptions::default();
        o.sensors.dvl_to_body = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        let e = validate_options(&o).unwrap_err();
        assert_eq!(e.field().as_deref(), Some("sensors.dvl_to_body"));
        let mut o = ImportOptions::default();
        o.topics.input_columns = InputColumns::Named(vec!["surge".into(), "speed".into()]);
        assert_eq!(
            validate_options(&o).unwrap_err().field().as_deref(),
            Some("topics.input_columns.named[1]")
        );
        let mut o = ImportOptions::default();
        o.topics.velocity_command = None;
        assert_eq!(
            validate_options(&o).unwrap_err().field().as_deref(),
            Some("topics.velocity_command")
        );
        let mut o = ImportOptions::default();
        o.limits.max_speed = f64::NAN;
        assert_eq!(
            validate_options(&o).unwrap_err().field().as_deref(),
            Some("limits.max_speed")
        );
    }

    #[test]
    fn query_style_overrides() {
        let mut o = ImportOptions::default();
        o.apply_override("dvl", "/rov/dvl").unwrap();
        o.apply_override("ranges", "a, b").unwrap();
        o.apply_override("attitude", "none").unwrap();
        o.apply_override("input", "thruster_command").unwrap();
        o.apply_override("frame", "enu").unwrap();
        o.apply_override("format", "rosbag").unwrap();
        o.apply_override("input_columns", "surge,yaw_rate").unwrap();
        assert_eq!(o.topics.dvl.as_deref(), Some("/rov/dvl"));
        assert_eq!(o.topics.ranges, ["a", "b"]);
        assert_eq!(o.topics.attitude, None);
        assert_eq!(o.topics.input, InputKind::ThrusterCommand);
        assert_eq!(o.frame, Frame::Enu);
        assert_eq!(
            o.topics.input_columns,
            InputColumns::Named(vec!["surge".into(), "yaw_rate".into()])
        );
        assert_eq!(
            o.apply_override("frame", "up").unwrap_err().field().as_deref(),
            Some("frame")
        );
        assert_eq!(
            o.apply_override("dvll", "x").unwrap_err().field().as_deref(),
            Some("dvll")
        );
        assert_eq!(
            o.apply_override("input_columns", "surge,speed").unwrap_err().code(),
            "import.invalid_option"
        );
        assert_eq!(
            o.topics.input_columns,
            InputColumns::Named(vec!["surge".into(), "yaw_rate".into()]),
            "a rejected override changes nothing"
        );
    }

    #[test]
    fn a_profile_replaces_topics_and_sensors_and_overrides_follow_it() {
        let flu = "name = \"std\"\nbody = \"flu\"\n[topics]\ninput = \"velocity_command\"\nvelocity_command = \"/cmd_vel\"\ndvl = \"/dvl\"\n[dvl]\nrotation = [[1,0,0],[0,1,0],[0,0,1]]\n";
        let mut o = ImportOptions::default();
        o.apply_overrides([("dvl", "/other"), ("profile", flu)]).unwrap();
        assert_eq!(o.profile, "std");
        assert_eq!(o.topics.dvl.as_deref(), Some("/other"), "the profile first, then the overrides");
        assert_eq!(o.topics.attitude, None, "nothing of the default profile is left");
        assert_eq!(o.sensors.dvl_to_body, frames::FLU_FRD);
        o.apply_override("optional", "current, ground_truth").unwrap();
        assert_eq!(o.topics.optional, [Role::Current, Role::GroundTruth]);
        assert_eq!(o.apply_override("optional", "sonar").unwrap_err().field().as_deref(), Some("topics.optional"));
        o.apply_override("dvl_to_body", "[[0,0,1],[0,-1,0],[1,0,0]]").unwrap();
        assert_eq!(o.sensors.dvl_to_body, frames::SAGA_DVL_TO_FRD);
        let e = o.apply_override("dvl_to_body", "[[1,0,0],[0,1,0],[0,0,-1]]").unwrap_err();
        assert_eq!(e.field().as_deref(), Some("sensors.dvl_to_body"));
        assert_eq!(o.apply_override("dvl_to_body", "identity").unwrap_err().field().as_deref(), Some("sensors.dvl_to_body"));
        o.apply_override("profile", "desistek_saga").unwrap();
        assert_eq!(o, ImportOptions::default());
        assert_eq!(o.apply_overrides([("profile", "desistek_saga"), ("profile", "x")]).unwrap_err().field().as_deref(), Some("profile"));
        // Another number of beam topics drops the profile's beam directions.
        o.apply_override("ranges", "a").unwrap();
        assert!(o.sensors.beams.is_empty());
        assert_eq!(o.apply_override("profile", "name = 1").unwrap_err().field().as_deref(), Some("profile"));
    }

    #[test]
    fn topic_names_resolve_under_the_namespace() {
        assert_eq!(resolve_topic("/desistek_saga", "dvl"), "/desistek_saga/dvl");
        assert_eq!(
            resolve_topic("/desistek_saga/", "/hydrodynamics/current_velocity"),
            "/hydrodynamics/current_velocity"
        );
        assert_eq!(resolve_topic("", "imu"), "/imu");
        assert_eq!(resolve_topic("rov", "imu"), "/rov/imu");
    }

    #[test]
    fn non_bags_are_rejected_by_format() {
        let e = import(b"hello world", &ImportOptions::default()).unwrap_err();
        assert_eq!(e.code(), "import.unknown_format");
        let mut mcap = MCAP_MAGIC.to_vec();
        mcap.extend_from_slice(&[0; 32]);
        assert!(import(&mcap, &ImportOptions::default()).is_err());
        let o = ImportOptions {
            format: Format::Mcap,
            ..Default::default()
        };
        assert_eq!(
            import(b"#ROSBAG V2.0\n", &o).unwrap_err().code(),
            "import.unknown_format"
        );
        let e = import(b"", &ImportOptions::default()).unwrap_err();
        assert_eq!(e.code(), "import.unknown_format");
    }
}
