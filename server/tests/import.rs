//! ROS1 bag import: synthetic bags written by a tiny bag writer (no `/work/shared` needed), and
//! the shared thesis runs when present (skipped with a message otherwise).

use std::path::PathBuf;

use proptest::prelude::*;
use sdpgd_server::runs::import::{self, ImportError, ImportOptions, InputColumns, Md5Check, TimeSource};
use sdpgd_server::runs::{Frame, InputKind, Run, Stream};

// ---------------------------------------------------------------------------------------------
// Message definitions as a ROS1 recorder stores them (test data: the importer must decode them
// from these texts, it has no copy of its own).

const SEP: &str = "================================================================================";

fn header_def() -> String {
    format!("{SEP}\nMSG: std_msgs/Header\n# Standard metadata\nuint32 seq\ntime stamp\nstring frame_id\n")
}
fn vector3_def() -> String {
    format!("{SEP}\nMSG: geometry_msgs/Vector3\n# a vector\n\nfloat64 x\nfloat64 y\nfloat64 z\n")
}
fn twist_def() -> String {
    format!("Vector3  linear\nVector3  angular\n\n{}", vector3_def())
}
fn twist_stamped_def() -> String {
    format!(
        "Header header\nTwist twist\n\n{}{SEP}\nMSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n\n{}",
        header_def(),
        vector3_def()
    )
}
fn float_stamped_def() -> String {
    format!("\nHeader header\nfloat64 data\n\n{}", header_def())
}
fn range_def() -> String {
    format!(
        "\nHeader header           # timestamp\n\nuint8 ULTRASOUND=0\nuint8 INFRARED=1\n\nuint8 radiation_type    # the type\n\nfloat32 field_of_view\nfloat32 min_range       # minimum range value [m]\nfloat32 max_range\n\nfloat32 range           # range data [m]\n{}",
        header_def()
    )
}
fn imu_def() -> String {
    format!(
        "\nHeader header\n\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance # Row major\n\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n\n{}{SEP}\nMSG: geometry_msgs/Quaternion\n\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n\n{}",
        header_def(),
        vector3_def()
    )
}
fn pose_defs() -> String {
    format!("{SEP}\nMSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n\n{SEP}\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n\n{SEP}\nMSG: geometry_msgs/Quaternion\n\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")
}
fn odometry_def() -> String {
    format!(
        "Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n\n{}{SEP}\nMSG: geometry_msgs/PoseWithCovariance\n\nPose pose\n\nfloat64[36] covariance\n\n{}{SEP}\nMSG: geometry_msgs/TwistWithCovariance\n\nTwist twist\n\nfloat64[36] covariance\n\n{SEP}\nMSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n\n{}",
        header_def(),
        pose_defs(),
        vector3_def()
    )
}
fn dvl_def(with_beam: bool) -> String {
    let beam = if with_beam {
        format!("{SEP}\nMSG: uuv_sensor_ros_plugins_msgs/DVLBeam\n# measured range [m] or < 0 if invalid\nfloat64 range\nfloat64 range_covariance\n\nfloat64 velocity # measured velocity\nfloat64 velocity_covariance\n\n# Beam link pose wrt DVL link frame\ngeometry_msgs/PoseStamped pose\n\n{SEP}\nMSG: geometry_msgs/PoseStamped\nHeader header\nPose pose\n\n{}", pose_defs())
    } else {
        String::new()
    };
    format!(
        "# DVL\n\nHeader header\n# Measured velocity [m/s]\ngeometry_msgs/Vector3 velocity\n# Row major, xyz axes\nfloat64[9] velocity_covariance\n# Altitude of the vehicle\nfloat64 altitude\nDVLBeam[] beams\n\n{}{}{beam}",
        header_def(),
        vector3_def()
    )
}

// Published md5sums of these types (what a recorder writes in the connection header).
const MD5_TWIST: &str = "9f195f881246fdfa2798d1d3eebca84a";
const MD5_TWIST_STAMPED: &str = "98d34b0043a2093cf9d9345ab6eef12e";
const MD5_RANGE: &str = "c005c34273dc426c67a020a87bc24148";
const MD5_IMU: &str = "6a62c6daae103f4ff57a132d6f95cec2";
const MD5_ODOMETRY: &str = "cd5e73d190d741a2f92e81eda573aca7";
const MD5_FLOAT_STAMPED: &str = "a6ff9cd6b1b1cc0b2a7fc8d6d3e2d6b0";
const MD5_DVL: &str = "4fdb3e5d5e1ec2b3b7bb3c9a12d5d4a1";

// ---------------------------------------------------------------------------------------------
// Message encoders (ROS1 wire format, written by hand for the test data).

#[derive(Default)]
struct Enc(Vec<u8>);
impl Enc {
    fn u8(mut self, v: u8) -> Self {
        self.0.push(v);
        self
    }
    fn u32(mut self, v: u32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f32(mut self, v: f32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f64(mut self, v: f64) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f64s(mut self, v: &[f64]) -> Self {
        for x in v {
            self = self.f64(*x);
        }
        self
    }
    fn str(self, s: &str) -> Self {
        let mut e = self.u32(s.len() as u32);
        e.0.extend_from_slice(s.as_bytes());
        e
    }
    fn header(self, seq: u32, stamp: f64, frame: &str) -> Self {
        let ns = (stamp * 1e9).round() as u64;
        self.u32(seq)
            .u32((ns / 1_000_000_000) as u32)
            .u32((ns % 1_000_000_000) as u32)
            .str(frame)
    }
}

// ---------------------------------------------------------------------------------------------
// A tiny ROS1 bag writer: chunked, none / bz2 / lz4, with index data, connection and chunk-info
// records, as `rosbag record` lays them out.

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Compression {
    None,
    Bz2,
    Lz4,
}

struct Conn {
    topic: String,
    ty: String,
    md5: String,
    def: String,
}

struct BagWriter {
    conns: Vec<Conn>,
    msgs: Vec<(u32, u64, Vec<u8>)>,
}

fn field(name: &str, value: &[u8]) -> Vec<u8> {
    let mut f = Vec::new();
    f.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
    f.extend_from_slice(name.as_bytes());
    f.push(b'=');
    f.extend_from_slice(value);
    f
}

fn record(header: &[Vec<u8>], data: &[u8]) -> Vec<u8> {
    let h: Vec<u8> = header.concat();
    let mut r = Vec::new();
    r.extend_from_slice(&(h.len() as u32).to_le_bytes());
    r.extend_from_slice(&h);
    r.extend_from_slice(&(data.len() as u32).to_le_bytes());
    r.extend_from_slice(data);
    r
}

fn time_bytes(ns: u64) -> Vec<u8> {
    let mut b = ((ns / 1_000_000_000) as u32).to_le_bytes().to_vec();
    b.extend_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    b
}

impl BagWriter {
    fn new() -> Self {
        BagWriter {
            conns: Vec::new(),
            msgs: Vec::new(),
        }
    }
    fn conn(&mut self, topic: &str, ty: &str, md5: &str, def: String) -> u32 {
        self.conns.push(Conn {
            topic: topic.into(),
            ty: ty.into(),
            md5: md5.into(),
            def,
        });
        (self.conns.len() - 1) as u32
    }
    fn msg(&mut self, conn: u32, t: f64, data: Vec<u8>) {
        self.msgs.push((conn, (t * 1e9).round() as u64, data));
    }
    fn conn_record(&self, id: u32) -> Vec<u8> {
        let c = &self.conns[id as usize];
        let data = [
            field("topic", c.topic.as_bytes()),
            field("type", c.ty.as_bytes()),
            field("md5sum", c.md5.as_bytes()),
            field("message_definition", c.def.as_bytes()),
            field("callerid", b"/gazebo"),
            field("latching", b"0"),
        ]
        .concat();
        record(
            &[
                field("op", &[0x07]),
                field("conn", &id.to_le_bytes()),
                field("topic", c.topic.as_bytes()),
            ],
            &data,
        )
    }
    /// Write the bag: messages sorted by time, `chunks` chunks.
    fn write(&self, compression: Compression, chunks: usize) -> Vec<u8> {
        let mut msgs: Vec<&(u32, u64, Vec<u8>)> = self.msgs.iter().collect();
        msgs.sort_by_key(|m| m.1);
        let per = msgs.len().div_ceil(chunks.max(1)).max(1);
        let mut body = Vec::new();
        let mut chunk_infos = Vec::new();
        let header_len = 13 + 4096 + 8;
        let mut seen = vec![false; self.conns.len()];
        let mut n_chunks = 0u32;
        for group in msgs.chunks(per) {
            let mut inner = Vec::new();
            let mut index: std::collections::BTreeMap<u32, Vec<(u64, u32)>> = Default::default();
            for (conn, t, data) in group.iter().map(|m| (m.0, m.1, &m.2)) {
                if !seen[conn as usize] {
                    seen[conn as usize] = true;
                    inner.extend(self.conn_record(conn));
                }
                index.entry(conn).or_default().push((t, inner.len() as u32));
                inner.extend(record(
                    &[
                        field("op", &[0x02]),
                        field("conn", &conn.to_le_bytes()),
                        field("time", &time_bytes(t)),
                    ],
                    data,
                ));
            }
            let (name, stored): (&[u8], Vec<u8>) = match compression {
                Compression::None => (b"none", inner.clone()),
                Compression::Bz2 => {
                    use std::io::Write;
                    let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
                    e.write_all(&inner).unwrap();
                    (b"bz2", e.finish().unwrap())
                }
                Compression::Lz4 => {
                    use std::io::Write;
                    let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                    e.write_all(&inner).unwrap();
                    let (out, r) = e.finish();
                    r.unwrap();
                    (b"lz4", out)
                }
            };
            let chunk_pos = (header_len + body.len()) as u64;
            body.extend(record(
                &[
                    field("op", &[0x05]),
                    field("compression", name),
                    field("size", &(inner.len() as u32).to_le_bytes()),
                ],
                &stored,
            ));
            for (conn, entries) in &index {
                let data: Vec<u8> = entries
                    .iter()
                    .flat_map(|(t, off)| [time_bytes(*t), off.to_le_bytes().to_vec()].concat())
                    .collect();
                body.extend(record(
                    &[
                        field("op", &[0x04]),
                        field("ver", &1u32.to_le_bytes()),
                        field("conn", &conn.to_le_bytes()),
                        field("count", &(entries.len() as u32).to_le_bytes()),
                    ],
                    &data,
                ));
            }
            let start = group.first().unwrap().1;
            let end = group.last().unwrap().1;
            let counts: Vec<u8> = index
                .iter()
                .flat_map(|(c, e)| [c.to_le_bytes(), (e.len() as u32).to_le_bytes()].concat())
                .collect();
            chunk_infos.push(record(
                &[
                    field("op", &[0x06]),
                    field("ver", &1u32.to_le_bytes()),
                    field("chunk_pos", &chunk_pos.to_le_bytes()),
                    field("start_time", &time_bytes(start)),
                    field("end_time", &time_bytes(end)),
                    field("count", &(index.len() as u32).to_le_bytes()),
                ],
                &counts,
            ));
            n_chunks += 1;
        }
        let index_pos = (header_len + body.len()) as u64;
        let mut out = b"#ROSBAG V2.0\n".to_vec();
        let hfields = [
            field("index_pos", &index_pos.to_le_bytes()),
            field("conn_count", &(self.conns.len() as u32).to_le_bytes()),
            field("chunk_count", &n_chunks.to_le_bytes()),
            field("op", &[0x03]),
        ];
        let hlen: usize = hfields.iter().map(|f| f.len()).sum();
        let pad = vec![b' '; 4096 - hlen];
        out.extend(record(&hfields, &pad));
        assert_eq!(out.len(), header_len, "bag header is padded to 4096 bytes");
        out.extend(body);
        for id in 0..self.conns.len() as u32 {
            out.extend(self.conn_record(id));
        }
        for c in chunk_infos {
            out.extend(c);
        }
        out
    }
}

// ---------------------------------------------------------------------------------------------
// The synthetic run: the vehicle heads east (ENU +x) at 1 m/s, with 0.1 m/s to its left and
// sinking at 0.05 m/s, starting 5 m deep; zero attitude in ENU/FLU.

const U: f64 = 1.0;
const V_LEFT: f64 = 0.1;
const W_UP: f64 = -0.05;
const DEPTH0: f64 = 5.0;
const DURATION: f64 = 6.0;
const SONAR_PERIOD: f64 = 0.15;

struct Synthetic {
    include_gt: bool,
    include_dvl_beam_def: bool,
    dvl_md5: &'static str,
    /// Extra trailing byte on imu message 3 (a decode error).
    corrupt_imu: bool,
}

impl Default for Synthetic {
    fn default() -> Self {
        Synthetic {
            include_gt: true,
            include_dvl_beam_def: true,
            dvl_md5: MD5_DVL,
            corrupt_imu: false,
        }
    }
}

fn steps(rate: f64, offset: f64) -> Vec<f64> {
    let n = ((DURATION - offset) * rate).floor() as usize;
    (0..n).map(|k| offset + k as f64 / rate).collect()
}

fn synthetic(s: &Synthetic) -> BagWriter {
    let mut w = BagWriter::new();
    let ns = "/desistek_saga";
    let cmd = w.conn(&format!("{ns}/cmd_vel"), "geometry_msgs/Twist", MD5_TWIST, twist_def());
    for (k, t) in steps(10.0, 0.1).into_iter().enumerate() {
        let yaw_rate = if k == 7 { f64::NAN } else { 0.0 };
        w.msg(cmd, t, Enc::default().f64s(&[U, 0.0, 0.0, 0.0, 0.0, yaw_rate]).0);
    }
    let thr: Vec<u32> = (0..3)
        .map(|i| {
            w.conn(
                &format!("{ns}/thrusters/{i}/input"),
                "uuv_gazebo_ros_plugins_msgs/FloatStamped",
                MD5_FLOAT_STAMPED,
                float_stamped_def(),
            )
        })
        .collect();
    for (k, t) in steps(20.0, 0.36).into_iter().enumerate() {
        for (i, &c) in thr.iter().enumerate() {
            let v = if i == 2 { 300.0 } else { -1000.0 - k as f64 };
            // Thruster 1's messages arrive 10 ms after the others.
            w.msg(
                c,
                t + if i == 1 { 0.01 } else { 0.0 },
                Enc::default().header(k as u32, t, "").f64(v).0,
            );
        }
    }
    let dvl_ty = "uuv_sensor_ros_plugins_msgs/DVL";
    let dvl = w.conn(&format!("{ns}/dvl"), dvl_ty, s.dvl_md5, dvl_def(s.include_dvl_beam_def));
    for (k, t) in steps(1.0 / SONAR_PERIOD, 0.42).into_iter().enumerate() {
        // DVL frame: z = surge, y = left sway, x = -up heave.
        let cov0 = if k == 5 { -1.0 } else { 0.0 };
        let mut e = Enc::default()
            .header(k as u32, t, "desistek_saga/dvl_link")
            .f64s(&[-W_UP, V_LEFT, U])
            .f64(cov0)
            .f64s(&[0.0; 8])
            .f64(DEPTH0);
        e = e.u32(1); // one beam
        e = e
            .f64s(&[DEPTH0, 0.0, U, 0.0])
            .header(0, t, "beam0")
            .f64s(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        w.msg(dvl, t, e.0);
    }
    let sonar: Vec<u32> = (0..4)
        .map(|i| {
            w.conn(
                &format!("{ns}/dvl_sonar{i}"),
                "sensor_msgs/Range",
                MD5_RANGE,
                range_def(),
            )
        })
        .collect();
    for (k, t) in steps(1.0 / SONAR_PERIOD, 0.16).into_iter().enumerate() {
        for (i, &c) in sonar.iter().enumerate() {
            let mut r = (DEPTH0 + 0.1 * i as f64 - 0.05 * t) as f32;
            if i == 1 && k == 3 {
                r = f32::INFINITY;
            }
            if i == 2 && k == 4 {
                r = 90.0; // above max_range
            }
            if i == 3 && k == 6 {
                r = f32::NAN;
            }
            // Header stamps lag the record time by one period, as in the thesis bags.
            let e = Enc::default()
                .header(k as u32, (t - SONAR_PERIOD).max(0.0), "sonar")
                .u8(0)
                .f32(0.06)
                .f32(0.55)
                .f32(81.0)
                .f32(r);
            w.msg(c, t, e.0);
        }
    }
    let imu = w.conn(&format!("{ns}/imu"), "sensor_msgs/Imu", MD5_IMU, imu_def());
    for (k, t) in steps(50.0, 0.25).into_iter().enumerate() {
        let q = if k == 10 {
            [f64::NAN, 0.0, 0.0, 1.0]
        } else if k == 11 {
            [0.0, 0.0, 0.0, 2.0]
        } else {
            [0.0, 0.0, 0.0, 1.0]
        };
        let mut e = Enc::default()
            .header(k as u32, t, "desistek_saga/imu_link")
            .f64s(&q)
            .f64s(&[0.0; 9])
            .f64s(&[0.0; 3])
            .f64s(&[0.0; 9])
            .f64s(&[0.0, 0.0, 9.8])
            .f64s(&[0.0; 9]);
        if s.corrupt_imu && k == 3 {
            e = e.u8(0);
        }
        w.msg(imu, t, e.0);
    }
    if s.include_gt {
        let gt = w.conn(
            &format!("{ns}/pose_gt"),
            "nav_msgs/Odometry",
            MD5_ODOMETRY,
            odometry_def(),
        );
        for (k, t) in steps(20.0, 0.26).into_iter().enumerate() {
            let e = Enc::default()
                .header(k as u32, t, "world")
                .str("desistek_saga/base_link")
                .f64s(&[U * t, V_LEFT * t, -DEPTH0 + W_UP * t, 0.0, 0.0, 0.0, 1.0])
                .f64s(&[0.0; 36])
                .f64s(&[U, V_LEFT, W_UP, 0.0, 0.0, 0.0])
                .f64s(&[0.0; 36]);
            w.msg(gt, t, e.0);
        }
        let cur = w.conn(
            "/hydrodynamics/current_velocity",
            "geometry_msgs/TwistStamped",
            MD5_TWIST_STAMPED,
            twist_stamped_def(),
        );
        for (k, t) in steps(20.0, 0.05).into_iter().enumerate() {
            w.msg(
                cur,
                t,
                Enc::default()
                    .header(k as u32, t, "/world")
                    .f64s(&[0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
                    .0,
            );
        }
    }
    w
}

fn bag(s: &Synthetic, c: Compression, chunks: usize) -> Vec<u8> {
    synthetic(s).write(c, chunks)
}

fn stream<'a>(s: &'a Option<Stream>, name: &str) -> &'a Stream {
    s.as_ref().unwrap_or_else(|| panic!("stream {name} missing"))
}

fn col(s: &Stream, name: &str) -> Vec<f64> {
    s.column(
        s.column_index(name)
            .unwrap_or_else(|| panic!("column {name} in {:?}", s.columns)),
    )
}

fn mean_finite(v: &[f64]) -> f64 {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    f.iter().sum::<f64>() / f.len() as f64
}

fn flags<'a>(r: &'a import::ImportReport, stream: &str, column: &str) -> &'a import::ColumnFlags {
    let s = r
        .streams
        .iter()
        .find(|s| s.stream == stream)
        .unwrap_or_else(|| panic!("stream report {stream}"));
    s.flagged.iter().find(|f| f.column == column).unwrap()
}

// ---------------------------------------------------------------------------------------------

#[test]
fn synthetic_bag_imports_in_ned_with_flags_and_rates() {
    let bytes = bag(&Synthetic::default(), Compression::None, 3);
    let out = import::import(
        &bytes,
        &ImportOptions {
            name: Some("synthetic".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let (run, rep) = (&out.run, &out.report);
    run.validate().unwrap();
    assert_eq!(run.frame, Frame::Ned);
    assert_eq!(rep.source_frame, Frame::Enu, "{}", rep.source_frame_evidence);
    assert!(rep.source_frame_evidence.contains("`world`"));
    assert_eq!(rep.compression, vec!["none".to_string()]);
    // Every topic's declared md5sum matches the one computed from its stored definition, except
    // the two custom types whose md5sums here are made up.
    for t in &rep.topics {
        let custom = t.type_name.starts_with("uuv_");
        assert_eq!(t.md5 == Md5Check::Ok, !custom, "{} {:?}", t.topic, t.md5);
    }
    // Rates from the record times.
    let rate = |topic: &str| rep.topics.iter().find(|t| t.topic == topic).unwrap().rate_hz.unwrap();
    assert!((rate("/desistek_saga/cmd_vel") - 10.0).abs() < 0.05);
    assert!((rate("/desistek_saga/imu") - 50.0).abs() < 0.2);
    assert!((rate("/desistek_saga/dvl") - 1.0 / SONAR_PERIOD).abs() < 0.05);
    assert!((rate("/desistek_saga/pose_gt") - 20.0).abs() < 0.1);

    // Inputs: six columns, FRD; the NaN yaw rate is null, never a number.
    let inputs = stream(&run.inputs, "inputs");
    assert_eq!(run.input_kind, Some(InputKind::VelocityCommand));
    assert_eq!(
        inputs.columns,
        ["surge", "sway", "heave", "roll_rate", "pitch_rate", "yaw_rate"]
    );
    assert!(col(inputs, "surge").iter().all(|&u| u == 1.0));
    assert_eq!(inputs.values[7][5], None);
    assert_eq!(flags(rep, "inputs", "yaw_rate").non_finite, 1);
    assert!(
        (inputs.t[0] - 0.05).abs() < 1e-9,
        "t = 0 is the first record time (0.05 s, the current)"
    );

    // DVL: FRD body u = surge, v = right sway (= -left), w = down heave (= -up).
    let dvl = stream(&run.dvl_velocity, "dvl");
    assert_eq!(dvl.columns, ["u", "v", "w"]);
    let ok: Vec<&Vec<Option<f64>>> = dvl.values.iter().filter(|r| r[0].is_some()).collect();
    assert_eq!(ok.len(), dvl.len() - 1);
    for r in ok {
        assert!(
            (r[0].unwrap() - U).abs() < 1e-12
                && (r[1].unwrap() + V_LEFT).abs() < 1e-12
                && (r[2].unwrap() + W_UP).abs() < 1e-12,
            "{r:?}"
        );
    }
    assert_eq!(
        dvl.values[5],
        vec![None, None, None],
        "covariance -1 marks the sample invalid"
    );
    assert_eq!(flags(rep, "dvl_velocity", "u").invalid, 1);

    // Ranges: four beams aligned on beam0's times; +Inf, > max_range and NaN flagged to null.
    let ranges = stream(&run.ranges, "ranges");
    assert_eq!(ranges.columns, ["beam0", "beam1", "beam2", "beam3"]);
    assert_eq!(ranges.values[3][1], None);
    assert_eq!(ranges.values[4][2], None);
    assert_eq!(ranges.values[6][3], None);
    assert_eq!(flags(rep, "ranges", "beam1").non_finite, 1);
    assert_eq!(flags(rep, "ranges", "beam2").out_of_range, 1);
    assert_eq!(flags(rep, "ranges", "beam3").non_finite, 1);
    assert!(ranges
        .values
        .iter()
        .flatten()
        .flatten()
        .all(|&r| r > 0.0 && r.is_finite()));
    let b0 = col(ranges, "beam0");
    for (k, &t) in ranges.t.iter().enumerate() {
        // Record times (the default): range = 5 - 0.05 t_record (t_record = run t + 0.05 s).
        assert!((b0[k] - (DEPTH0 - 0.05 * (t + 0.05))).abs() < 1e-5, "k={k}");
    }
    let lag = rep
        .topics
        .iter()
        .find(|t| t.topic == "/desistek_saga/dvl_sonar0")
        .unwrap()
        .header_lag_s
        .unwrap();
    assert!((lag - SONAR_PERIOD).abs() < 0.01, "sonar header lag {lag}");

    // Attitude: level, heading east = yaw +90° in NED; the NaN and the non-unit quaternion null.
    let att = stream(&run.attitude, "attitude");
    assert_eq!(att.values[10], vec![None, None, None]);
    assert_eq!(att.values[11], vec![None, None, None]);
    assert_eq!(flags(rep, "attitude", "yaw").non_finite, 1);
    assert_eq!(flags(rep, "attitude", "yaw").out_of_range, 1);
    assert!((mean_finite(&col(att, "yaw")) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    assert!(mean_finite(&col(att, "roll")).abs() < 1e-12 && mean_finite(&col(att, "pitch")).abs() < 1e-12);

    // Ground truth in NED: north = ENU y, east = ENU x (the motion), down = -ENU z (depth > 0).
    let gt = run.ground_truth.as_ref().unwrap();
    let pos = stream(&gt.position, "gt");
    let (x, y, z) = (col(pos, "x"), col(pos, "y"), col(pos, "z"));
    let n = pos.len() - 1;
    let dt = pos.t[n] - pos.t[0];
    assert!(((y[n] - y[0]) / dt - U).abs() < 1e-6, "moves east at 1 m/s");
    assert!(((x[n] - x[0]) / dt - V_LEFT).abs() < 1e-6, "left of east is north");
    assert!(
        (z[0] - (DEPTH0 - W_UP * (pos.t[0] + 0.05))).abs() < 1e-9 && z[0] > 4.9,
        "depth ≈ 5 m, positive down"
    );
    let cur = stream(&gt.current, "current");
    assert!(
        col(cur, "cy").iter().all(|&c| (c - 0.2).abs() < 1e-12),
        "current along ENU x is NED y"
    );
    assert!(col(cur, "cx").iter().all(|&c| c == 0.0));
    let gatt = stream(&gt.attitude, "gt attitude");
    assert!((mean_finite(&col(gatt, "yaw")) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);

    // The run survives a JSON round trip (what the service stores; serde_json's default float
    // parsing may differ in the last bit, hence the tolerance), with nulls kept as nulls.
    let json = serde_json::to_string(run).unwrap();
    let back: Run = serde_json::from_str(&json).unwrap();
    back.validate().unwrap();
    for (a, b) in [
        (&run.inputs, &back.inputs),
        (&run.dvl_velocity, &back.dvl_velocity),
        (&run.ranges, &back.ranges),
        (&run.attitude, &back.attitude),
    ] {
        let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
        assert_eq!(a.columns, b.columns);
        assert!(a
            .t
            .iter()
            .zip(&b.t)
            .all(|(x, y)| (x - y).abs() <= 1e-12 * x.abs().max(1.0)));
        for (ra, rb) in a.values.iter().zip(&b.values) {
            for (x, y) in ra.iter().zip(rb) {
                assert_eq!(x.is_some(), y.is_some());
                if let (Some(x), Some(y)) = (x, y) {
                    assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0));
                }
            }
        }
    }
}

#[test]
fn enu_output_keeps_gazebo_axes() {
    let bytes = bag(&Synthetic::default(), Compression::None, 1);
    let o = ImportOptions {
        frame: Frame::Enu,
        ..Default::default()
    };
    let run = import::import(&bytes, &o).unwrap().run;
    assert_eq!(run.frame, Frame::Enu);
    let pos = stream(&run.ground_truth.as_ref().unwrap().position, "gt");
    let (x, z) = (col(pos, "x"), col(pos, "z"));
    let n = pos.len() - 1;
    assert!(
        ((x[n] - x[0]) / (pos.t[n] - pos.t[0]) - U).abs() < 1e-6,
        "moves +x at 1 m/s"
    );
    assert!(z.iter().all(|&z| z < -4.9), "z up: depth 5 m is z ≈ -5");
    // FLU body: v = left sway, w = up heave.
    let dvl = stream(&run.dvl_velocity, "dvl");
    assert!((dvl.values[0][1].unwrap() - V_LEFT).abs() < 1e-12 && (dvl.values[0][2].unwrap() - W_UP).abs() < 1e-12);
    let att = stream(&run.attitude, "att");
    assert!(col(att, "yaw")
        .iter()
        .filter(|x| x.is_finite())
        .all(|y| y.abs() < 1e-12));
}

#[test]
fn compressed_chunks_give_the_same_run() {
    let s = Synthetic::default();
    let reference = import::import(&bag(&s, Compression::None, 1), &ImportOptions::default()).unwrap();
    for (c, chunks) in [
        (Compression::Bz2, 1),
        (Compression::Bz2, 5),
        (Compression::Lz4, 1),
        (Compression::Lz4, 7),
        (Compression::None, 9),
    ] {
        let out = import::import(&bag(&s, c, chunks), &ImportOptions::default()).unwrap();
        assert_eq!(out.run, reference.run, "{c:?} x{chunks}");
        assert_eq!(out.report.streams, reference.report.streams);
        let want = match c {
            Compression::None => "none",
            Compression::Bz2 => "bz2",
            Compression::Lz4 => "lz4",
        };
        assert_eq!(out.report.compression, vec![want.to_string()]);
    }
}

/// A whole-file compressed recording (zstd as in `.mcap.zstd` / `.bag.zst`, bzip2, an LZ4 frame)
/// is decompressed and gives the run of the uncompressed file, said so in the notes; gzip and a
/// ROS 2 sqlite3 storage file are refused with what to do.
#[test]
fn whole_file_compression_is_read_and_the_unreadable_is_named() {
    use std::io::Write;
    let raw = bag(&Synthetic::default(), Compression::None, 1);
    let reference = import::import(&raw, &ImportOptions::default()).unwrap();
    let zstd = zstd::encode_all(raw.as_slice(), 3).unwrap();
    let bz2 = {
        let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
        e.write_all(&raw).unwrap();
        e.finish().unwrap()
    };
    let lz4 = {
        let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
        e.write_all(&raw).unwrap();
        let (v, r) = e.finish();
        r.unwrap();
        v
    };
    for (kind, bytes) in [("zstd", zstd), ("bzip2", bz2), ("lz4", lz4)] {
        let out = import::import(&bytes, &ImportOptions::default()).unwrap_or_else(|e| panic!("{kind}: {e}"));
        assert_eq!(out.run, reference.run, "{kind}");
        assert!(out.report.notes[0].contains(&format!("{kind}-compressed as a whole")), "{kind}: {:?}", out.report.notes);
    }
    let damaged = [0x28, 0xB5, 0x2F, 0xFD, 1, 2, 3, 4, 5];
    let e = import::import(&damaged, &ImportOptions::default()).unwrap_err().to_string();
    assert!(e.contains("zstd-compressed file") && e.contains("cannot decompress"), "{e}");
    let e = import::import(&[0x1F, 0x8B, 8, 0, 0, 0], &ImportOptions::default()).unwrap_err().to_string();
    assert!(e.contains("gzip") && e.contains("gunzip"), "{e}");
    // A ROS 2 sqlite3 file without message definitions (recorded before Iron) is refused with
    // what to do; a damaged one says so.
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let legacy = std::fs::read(fixtures.join("humble_no_definitions.db3")).unwrap();
    let e = import::import(&legacy, &ImportOptions::default()).unwrap_err();
    assert_eq!(e.code(), "import.unsupported_format");
    let e = e.to_string();
    assert!(e.contains("sqlite3") && e.contains(".db3") && e.contains("message definitions") && e.contains("mcap"), "{e}");
    let mut db3 = b"SQLite format 3\0".to_vec();
    db3.resize(4096, 0);
    let e = import::import(&db3, &ImportOptions::default()).unwrap_err();
    assert_eq!(e.code(), "import.corrupt", "{e}");
    assert!(e.to_string().contains(".db3"), "{e}");
    let o = ImportOptions { format: import::Format::Mcap, ..Default::default() };
    assert_eq!(import::import(&legacy, &o).unwrap_err().code(), "import.unknown_format");
}

#[test]
fn header_time_option_uses_the_stamps() {
    let bytes = bag(&Synthetic::default(), Compression::None, 2);
    let rec = import::import(&bytes, &ImportOptions::default()).unwrap().run;
    let hdr = import::import(
        &bytes,
        &ImportOptions {
            time: TimeSource::Header,
            ..Default::default()
        },
    )
    .unwrap()
    .run;
    let (a, b) = (stream(&rec.ranges, "r"), stream(&hdr.ranges, "r"));
    // Stamps lag by one period; the first stamp is clamped at 0, so compare from the second.
    for k in 2..a.len() {
        assert!((a.t[k] - b.t[k] - SONAR_PERIOD).abs() < 1e-6, "k={k}");
    }
    // cmd_vel (a Twist) has no header: record time either way.
    assert_eq!(stream(&rec.inputs, "i").t, stream(&hdr.inputs, "i").t);
}

#[test]
fn thruster_commands_as_inputs() {
    let bytes = bag(&Synthetic::default(), Compression::None, 2);
    let mut o = ImportOptions::default();
    o.topics.input = InputKind::ThrusterCommand;
    let out = import::import(&bytes, &o).unwrap();
    let inputs = stream(&out.run.inputs, "inputs");
    assert_eq!(out.run.input_kind, Some(InputKind::ThrusterCommand));
    assert_eq!(inputs.columns, ["thruster0", "thruster1", "thruster2"]);
    // Thruster 1 arrives 10 ms late: still matched to thruster 0's sample (within half a period).
    for (k, row) in inputs.values.iter().enumerate() {
        assert_eq!(row[0], Some(-1000.0 - k as f64));
        assert_eq!(row[1], row[0]);
        assert_eq!(row[2], Some(300.0));
    }
    assert_eq!(flags(&out.report, "inputs", "thruster1").unmatched, 0);
}

#[test]
fn input_columns_subset() {
    let bytes = bag(&Synthetic::default(), Compression::None, 1);
    let mut o = ImportOptions::default();
    o.topics.input_columns = InputColumns::Nonzero;
    let run = import::import(&bytes, &o).unwrap().run;
    assert_eq!(stream(&run.inputs, "i").columns, ["surge"]);
    o.topics.input_columns = InputColumns::Named(vec!["yaw_rate".into(), "surge".into()]);
    let run = import::import(&bytes, &o).unwrap().run;
    let i = stream(&run.inputs, "i");
    assert_eq!(i.columns, ["yaw_rate", "surge"]);
    assert_eq!(i.values[7], vec![None, Some(1.0)]);
}

#[test]
fn missing_topics_and_optional_ground_truth() {
    let no_gt = bag(
        &Synthetic {
            include_gt: false,
            ..Default::default()
        },
        Compression::None,
        1,
    );
    // The built-in profile expects a ground truth (UUV Simulator records one): without it the
    // import is refused, naming the role and how to import without it.
    let e = import::import(&no_gt, &ImportOptions::default()).unwrap_err();
    assert_eq!(e.code(), "import.missing_topic");
    assert!(e.to_string().contains("/desistek_saga/pose_gt") && e.to_string().contains("optional=ground_truth"), "{e}");
    let mut optional = ImportOptions::default();
    optional.apply_override("optional", "ground_truth,current").unwrap();
    let out = import::import(&no_gt, &optional).unwrap();
    assert!(out.run.ground_truth.is_none());
    assert!(
        out.report.notes.iter().any(|n| n.contains("no ground truth")),
        "{:?}",
        out.report.notes
    );
    let role = out.report.roles.iter().find(|r| r.role == "ground_truth").unwrap();
    assert_eq!((role.status, role.optional, role.messages), (import::RoleStatus::AbsentOptional, true, 0));
    let dvl = out.report.roles.iter().find(|r| r.role == "dvl").unwrap();
    assert_eq!(dvl.status, import::RoleStatus::Imported);
    assert_eq!(dvl.topics, ["/desistek_saga/dvl"]);
    assert!(dvl.messages > 0 && dvl.first_t.unwrap() < dvl.last_t.unwrap());
    let thr = out.report.roles.iter().find(|r| r.role == "thruster_commands").unwrap();
    assert_eq!(thr.status, import::RoleStatus::NotUsed);
    assert_eq!(out.report.source_frame, Frame::Enu);
    assert!(out.report.source_frame_evidence.contains("assumed ENU"));

    let mut o = optional.clone();
    o.topics.dvl = Some("dvl_missing".into());
    match import::import(&no_gt, &o).unwrap_err() {
        ImportError::MissingTopic { topic, role, available, .. } => {
            assert_eq!(topic, "/desistek_saga/dvl_missing");
            assert_eq!(role, "DVL velocity");
            assert!(available.contains("/desistek_saga/dvl,"), "{available}");
        }
        e => panic!("{e}"),
    }
    let mut o = optional.clone();
    o.topics.namespace = "/other_rov".into();
    let e = import::import(&no_gt, &o).unwrap_err();
    assert_eq!(e.code(), "import.missing_topic");
    assert!(e.to_string().contains("/other_rov/cmd_vel"), "{e}");
    // A role pointed at a topic of the wrong type names the missing field.
    let mut o = optional.clone();
    o.topics.attitude = Some("cmd_vel".into());
    let e = import::import(&no_gt, &o).unwrap_err();
    assert_eq!(e.code(), "import.missing_field");
    assert!(
        e.to_string().contains("orientation") && e.to_string().contains("/desistek_saga/cmd_vel"),
        "{e}"
    );
}

#[test]
fn unknown_types_and_bad_messages_name_topic_and_type() {
    let b = bag(
        &Synthetic {
            include_dvl_beam_def: false,
            ..Default::default()
        },
        Compression::None,
        2,
    );
    match import::import(&b, &ImportOptions::default()).unwrap_err() {
        ImportError::UnknownType {
            topic,
            type_name,
            detail,
        } => {
            assert_eq!(topic, "/desistek_saga/dvl");
            assert_eq!(type_name, "uuv_sensor_ros_plugins_msgs/DVL");
            assert!(detail.contains("uuv_sensor_ros_plugins_msgs/DVLBeam"), "{detail}");
        }
        e => panic!("{e}"),
    }
    // Without the DVL role the same bag imports (the unusable topic is only reported).
    let mut o = ImportOptions::default();
    o.topics.dvl = None;
    let out = import::import(&b, &o).unwrap();
    assert!(out.run.dvl_velocity.is_none());
    assert_eq!(
        out.report
            .topics
            .iter()
            .find(|t| t.topic.ends_with("/dvl"))
            .unwrap()
            .md5,
        Md5Check::Unparsed
    );

    let b = bag(
        &Synthetic {
            corrupt_imu: true,
            ..Default::default()
        },
        Compression::Lz4,
        2,
    );
    match import::import(&b, &ImportOptions::default()).unwrap_err() {
        ImportError::Decode {
            topic, index, detail, ..
        } => {
            assert_eq!(topic, "/desistek_saga/imu");
            assert_eq!(index, 3);
            assert!(
                detail.contains("left over") && detail.contains("sensor_msgs/Imu"),
                "{detail}"
            );
        }
        e => panic!("{e}"),
    }
}

#[test]
fn md5_mismatch_is_reported() {
    let b = bag(
        &Synthetic {
            dvl_md5: "00000000000000000000000000000000",
            ..Default::default()
        },
        Compression::None,
        1,
    );
    let out = import::import(&b, &ImportOptions::default()).unwrap();
    assert!(out
        .report
        .notes
        .iter()
        .any(|n| n.contains("/desistek_saga/dvl") && n.contains("md5sum")));
}

#[test]
fn computed_md5sums_of_the_custom_types() {
    // With the md5sums the importer computes written into the bag, every topic checks out.
    let probe = import::import(
        &bag(&Synthetic::default(), Compression::None, 1),
        &ImportOptions::default(),
    )
    .unwrap();
    let dvl = probe.report.topics.iter().find(|t| t.topic.ends_with("/dvl")).unwrap();
    assert_eq!(dvl.md5, Md5Check::Mismatch);
    let note = probe
        .report
        .notes
        .iter()
        .find(|n| n.contains("/desistek_saga/dvl`"))
        .unwrap();
    let computed = note.rsplit('(').next().unwrap().trim_end_matches(')').to_string();
    assert_eq!(computed.len(), 32);
    let leaked: &'static str = Box::leak(computed.into_boxed_str());
    let out = import::import(
        &bag(
            &Synthetic {
                dvl_md5: leaked,
                ..Default::default()
            },
            Compression::None,
            1,
        ),
        &ImportOptions::default(),
    )
    .unwrap();
    assert_eq!(
        out.report
            .topics
            .iter()
            .find(|t| t.topic.ends_with("/dvl"))
            .unwrap()
            .md5,
        Md5Check::Ok
    );
}

#[test]
fn truncated_bags_are_errors_at_every_cut() {
    for c in [Compression::None, Compression::Bz2, Compression::Lz4] {
        let b = bag(&Synthetic::default(), c, 4);
        let step = (b.len() / 400).max(1);
        for cut in (0..b.len()).step_by(step).chain([b.len() - 1]) {
            let e = import::import(&b[..cut], &ImportOptions::default());
            assert!(e.is_err(), "{c:?}: cut at {cut} of {} imported", b.len());
        }
    }
    let b = bag(&Synthetic::default(), Compression::None, 2);
    match import::import(&b[..b.len() / 2], &ImportOptions::default()).unwrap_err() {
        ImportError::Truncated { offset, len, .. } => assert!(offset > len),
        e => panic!("{e}"),
    }
}

#[test]
fn unindexed_bag_is_a_clear_error() {
    let mut b = bag(&Synthetic::default(), Compression::None, 2);
    // index_pos is the first header field: its value follows `index_pos=` at byte 13 + 4 + 4 + 10.
    let at = 13 + 4 + 4 + "index_pos=".len();
    b[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
    assert_eq!(
        import::import(&b, &ImportOptions::default()).unwrap_err(),
        ImportError::Unindexed
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Bit flips anywhere: the importer returns (an error or a run), it never panics.
    #[test]
    fn bit_flipped_bags_never_panic(seed in any::<u64>(), flips in 1usize..8, comp in 0u8..3) {
        let c = [Compression::None, Compression::Bz2, Compression::Lz4][comp as usize];
        let mut b = small_bag(c);
        let mut s = seed;
        for _ in 0..flips {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let pos = (s >> 11) as usize % b.len();
            b[pos] ^= 1 << ((s >> 3) % 8);
        }
        let r = import::import(&b, &ImportOptions::default());
        if let Ok(out) = r {
            prop_assert!(out.run.validate().is_ok());
        }
    }

    /// Truncation plus garbage appended: always an error.
    #[test]
    fn truncated_bags_with_garbage_are_errors(cut in 0.0f64..1.0, garbage in proptest::collection::vec(any::<u8>(), 0..64)) {
        let b = small_bag(Compression::Lz4);
        let n = ((b.len() as f64) * cut) as usize;
        let mut t = b[..n].to_vec();
        t.extend_from_slice(&garbage);
        prop_assert!(import::import(&t, &ImportOptions::default()).is_err());
    }
}

fn small_bag(c: Compression) -> Vec<u8> {
    use std::sync::OnceLock;
    static BAGS: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    BAGS.get_or_init(|| {
        [Compression::None, Compression::Bz2, Compression::Lz4]
            .iter()
            .map(|&c| bag(&Synthetic::default(), c, 3))
            .collect()
    })[c as usize]
        .clone()
}

// ---------------------------------------------------------------------------------------------
// The shared thesis runs.

fn thesis_runs() -> Option<PathBuf> {
    let ci = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/thesis-runs");
    let local = PathBuf::from("/work/shared/data/thesis-runs");
    [ci, local]
        .into_iter()
        .find(|p| p.join("S0.22_D10_R0.5_D0_Test1.bag").is_file())
}

fn interp(t: &[f64], v: &[f64], at: f64) -> f64 {
    let i = t.partition_point(|&x| x < at);
    if i == 0 || i >= t.len() {
        return f64::NAN;
    }
    let a = (at - t[i - 1]) / (t[i] - t[i - 1]);
    v[i - 1] * (1.0 - a) + v[i] * a
}

#[test]
fn thesis_bag_imports_with_the_readme_rates_and_frames() {
    let Some(dir) = thesis_runs() else {
        eprintln!("SKIPPED thesis_bag_imports_with_the_readme_rates_and_frames: no thesis runs at ../../shared/data/thesis-runs or /work/shared/data/thesis-runs");
        return;
    };
    let bytes = std::fs::read(dir.join("S0.22_D10_R0.5_D0_Test1.bag")).unwrap();
    let out = import::import(
        &bytes,
        &ImportOptions {
            name: Some("D0_Test1".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let (run, rep) = (&out.run, &out.report);
    assert_eq!(rep.source_frame, Frame::Enu, "Gazebo world");
    // Every stored definition reproduces its declared md5sum (the custom UUV types included).
    for t in &rep.topics {
        assert_eq!(t.md5, Md5Check::Ok, "{}", t.topic);
    }
    let rate = |topic: &str| {
        rep.topics
            .iter()
            .find(|t| t.topic == format!("/desistek_saga/{topic}"))
            .unwrap()
            .rate_hz
            .unwrap()
    };
    for (topic, want) in [
        ("cmd_vel", 10.0),
        ("dvl", 6.67),
        ("dvl_sonar0", 6.67),
        ("imu", 50.0),
        ("pose_gt", 20.0),
        ("thrusters/0/input", 20.0),
    ] {
        let r = rate(topic);
        assert!((r - want).abs() / want < 0.01, "{topic}: {r} Hz, README says {want}");
    }
    assert!(rep.duration > 50.0 && rep.duration < 60.0);
    // Surge ≈ 1 m/s (after the first seconds of acceleration), sway and heave ≈ 0.
    let dvl = stream(&run.dvl_velocity, "dvl");
    let late: Vec<usize> = (0..dvl.len()).filter(|&k| dvl.t[k] > 5.0).collect();
    let u = col(dvl, "u");
    let mu = late.iter().map(|&k| u[k]).sum::<f64>() / late.len() as f64;
    assert!((mu - 1.0).abs() < 0.05, "surge {mu}");
    // Depth ≈ 5 m, positive down, moving east in NED.
    let gt = run.ground_truth.as_ref().unwrap();
    let pos = stream(&gt.position, "gt");
    let z = col(pos, "z");
    assert!(z.iter().all(|&z| (z - 5.0).abs() < 0.3), "depth");
    let y = col(pos, "y");
    assert!(y[y.len() - 1] - y[0] > 45.0, "east along the track");
    // Ranges finite and positive (dvl_sonar0 is the thesis' depth measurement).
    let ranges = stream(&run.ranges, "ranges");
    assert!(ranges.values.iter().all(|r| r[0].is_some_and(|x| x > 0.0)));
    assert!(ranges
        .values
        .iter()
        .flatten()
        .flatten()
        .all(|&x| x.is_finite() && x > 0.0));
    assert!(gt.current.is_some() && gt.attitude.is_some());
    // The DVL rotation against ground truth: pose_gt velocity (differentiated, NED), rotated into
    // the FRD body with the ground-truth attitude, vs the converted DVL velocity.
    let gatt = stream(&gt.attitude, "gt att");
    let (px, py, pz) = (col(pos, "x"), col(pos, "y"), col(pos, "z"));
    let (gr, gp, gy) = (col(gatt, "roll"), col(gatt, "pitch"), col(gatt, "yaw"));
    let mut sq = [0.0f64; 3];
    let mut n = 0;
    for &k in &late {
        let t = dvl.t[k];
        let h = 0.05;
        let vw = [
            (interp(&pos.t, &px, t + h) - interp(&pos.t, &px, t - h)) / (2.0 * h),
            (interp(&pos.t, &py, t + h) - interp(&pos.t, &py, t - h)) / (2.0 * h),
            (interp(&pos.t, &pz, t + h) - interp(&pos.t, &pz, t - h)) / (2.0 * h),
        ];
        let r = import::frames::matrix_zyx([
            interp(&gatt.t, &gr, t),
            interp(&gatt.t, &gp, t),
            interp(&gatt.t, &gy, t),
        ]);
        // body = Rᵀ world
        let vb: Vec<f64> = (0..3).map(|i| (0..3).map(|j| r[j][i] * vw[j]).sum()).collect();
        if vb.iter().any(|x| !x.is_finite()) || dvl.values[k][0].is_none() {
            continue;
        }
        for i in 0..3 {
            sq[i] += (vb[i] - dvl.values[k][i].unwrap()).powi(2);
        }
        n += 1;
    }
    let rms: Vec<f64> = sq.iter().map(|s| (s / n as f64).sqrt()).collect();
    eprintln!("DVL vs pose_gt body velocity RMS (u, v, w) over {n} samples: {rms:?}");
    assert!(n > 250);
    // Sway and heave are tiny here (|v| ~ 1e-4, |w| ~ 2e-3 m/s), so a sign error would show as an
    // RMS of about twice those: the bounds are well below that.
    assert!(rms[0] < 0.03 && rms[1] < 2e-5 && rms[2] < 5e-4, "{rms:?}");
    // IMU attitude vs ground-truth attitude.
    let att = stream(&run.attitude, "att");
    let yaw = col(att, "yaw");
    let mut worst: f64 = 0.0;
    for k in (0..att.len()).step_by(10) {
        let g = interp(&gatt.t, &gy, att.t[k]);
        if g.is_finite() {
            worst = worst.max((yaw[k] - g).abs());
        }
    }
    assert!(worst < 0.01, "imu yaw vs pose_gt yaw: {worst}");
    assert!(
        (mean_finite(&yaw) - std::f64::consts::FRAC_PI_2).abs() < 0.05,
        "heading east"
    );
}

#[test]
fn every_thesis_bag_imports() {
    let Some(dir) = thesis_runs() else {
        eprintln!("SKIPPED every_thesis_bag_imports: no thesis runs at ../../shared/data/thesis-runs or /work/shared/data/thesis-runs");
        return;
    };
    let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bag"))
        .collect();
    names.sort();
    assert_eq!(names.len(), 14);
    for p in names {
        let bytes = std::fs::read(&p).unwrap();
        let t0 = std::time::Instant::now();
        let out = import::import(&bytes, &ImportOptions::default()).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let flagged: usize = out
            .report
            .streams
            .iter()
            .flat_map(|s| &s.flagged)
            .map(|f| f.non_finite + f.out_of_range + f.invalid + f.unmatched)
            .sum();
        let dropped: usize = out.report.streams.iter().map(|s| s.dropped_duplicate_times).sum();
        eprintln!(
            "{}: {} messages, {:.1} s, {} flagged, {} duplicate times dropped, imported in {:.2} s",
            p.file_name().unwrap().to_string_lossy(),
            out.report.messages,
            out.report.duration,
            flagged,
            dropped,
            t0.elapsed().as_secs_f64()
        );
        assert!(out.report.topics.iter().all(|t| t.md5 == Md5Check::Ok));
        assert!(out
            .run
            .ground_truth
            .as_ref()
            .and_then(|g| g.position.as_ref())
            .is_some_and(|p| p.len() > 900));
    }
}

// ---------------------------------------------------------------------------------------------
// MCAP (ROS2): CDR messages with ros2msg schemas, written with the mcap crate's writer.

fn ros2_header_defs() -> String {
    format!("{SEP}\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n{SEP}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
}

/// XCDR1 little-endian encoder (alignment from the end of the 4-byte encapsulation header).
struct CdrEnc(Vec<u8>);
impl CdrEnc {
    fn new() -> Self {
        CdrEnc(vec![0x00, 0x01, 0x00, 0x00])
    }
    fn align(mut self, n: usize) -> Self {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
        self
    }
    fn u8(mut self, v: u8) -> Self {
        self.0.push(v);
        self
    }
    fn i32(self, v: i32) -> Self {
        let mut s = self.align(4);
        s.0.extend_from_slice(&v.to_le_bytes());
        s
    }
    fn u32(self, v: u32) -> Self {
        let mut s = self.align(4);
        s.0.extend_from_slice(&v.to_le_bytes());
        s
    }
    fn f32(self, v: f32) -> Self {
        let mut s = self.align(4);
        s.0.extend_from_slice(&v.to_le_bytes());
        s
    }
    fn f64s(self, v: &[f64]) -> Self {
        let mut s = self;
        for x in v {
            s = s.align(8);
            s.0.extend_from_slice(&x.to_le_bytes());
        }
        s
    }
    fn str(self, v: &str) -> Self {
        let mut s = self.u32(v.len() as u32 + 1);
        s.0.extend_from_slice(v.as_bytes());
        s.0.push(0);
        s
    }
    fn header(self, stamp: f64, frame: &str) -> Self {
        let ns = (stamp * 1e9).round() as i64;
        self.i32((ns / 1_000_000_000) as i32)
            .u32((ns % 1_000_000_000) as u32)
            .str(frame)
    }
}

/// A tiny MCAP writer: schema and channel records up front, messages in chunks of `per_chunk`
/// (compressed with `compression`: "", "lz4" or "zstd"), data end, footer, magic.
struct McapWriter {
    head: Vec<u8>,
    ids: u16,
    /// Written as the first chunk's first record's length (before compression and CRC, so
    /// that only the length is wrong).
    corrupt_len: Option<u64>,
}

fn mcap_record(op: u8, content: &[u8]) -> Vec<u8> {
    let mut r = vec![op];
    r.extend_from_slice(&(content.len() as u64).to_le_bytes());
    r.extend_from_slice(content);
    r
}

fn mcap_str(s: &str) -> Vec<u8> {
    let mut b = (s.len() as u32).to_le_bytes().to_vec();
    b.extend_from_slice(s.as_bytes());
    b
}

impl McapWriter {
    fn new() -> Self {
        let mut head = b"\x89MCAP0\r\n".to_vec();
        head.extend(mcap_record(0x01, &[mcap_str("ros2"), mcap_str("sdpgd test")].concat()));
        McapWriter { head, ids: 0, corrupt_len: None }
    }
    fn channel(&mut self, topic: &str, ty: &str, def: String) -> u16 {
        self.ids += 1;
        let id = self.ids;
        let schema = [
            id.to_le_bytes().to_vec(),
            mcap_str(ty),
            mcap_str("ros2msg"),
            mcap_str(&def),
        ]
        .concat();
        self.head.extend(mcap_record(0x03, &schema));
        let channel = [
            id.to_le_bytes().to_vec(),
            id.to_le_bytes().to_vec(),
            mcap_str(topic),
            mcap_str("cdr"),
            0u32.to_le_bytes().to_vec(),
        ]
        .concat();
        self.head.extend(mcap_record(0x04, &channel));
        id
    }
    fn finish(self, msgs: &[(u16, f64, Vec<u8>)], compression: &str, per_chunk: usize) -> Vec<u8> {
        let mut out = self.head;
        for (ci, group) in msgs.chunks(per_chunk).enumerate() {
            let mut recs = Vec::new();
            for (k, (c, t, data)) in group.iter().enumerate() {
                let ns = (t * 1e9).round() as u64;
                let m = [
                    c.to_le_bytes().to_vec(),
                    ((ci * per_chunk + k) as u32).to_le_bytes().to_vec(),
                    ns.to_le_bytes().to_vec(),
                    ns.to_le_bytes().to_vec(),
                    data.clone(),
                ]
                .concat();
                recs.extend(mcap_record(0x05, &m));
            }
            if let (0, Some(len)) = (ci, self.corrupt_len) {
                recs[1..9].copy_from_slice(&len.to_le_bytes());
            }
            let stored = match compression {
                "" => recs.clone(),
                "lz4" => {
                    use std::io::Write;
                    let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                    e.write_all(&recs).unwrap();
                    let (o, r) = e.finish();
                    r.unwrap();
                    o
                }
                "zstd" => zstd::encode_all(&recs[..], 3).unwrap(),
                _ => unreachable!(),
            };
            let start = (group[0].1 * 1e9) as u64;
            let end = (group[group.len() - 1].1 * 1e9) as u64;
            let chunk = [
                start.to_le_bytes().to_vec(),
                end.to_le_bytes().to_vec(),
                (recs.len() as u64).to_le_bytes().to_vec(),
                crc32fast::hash(&recs).to_le_bytes().to_vec(),
                mcap_str(compression),
                (stored.len() as u64).to_le_bytes().to_vec(),
                stored,
            ]
            .concat();
            out.extend(mcap_record(0x06, &chunk));
        }
        out.extend(mcap_record(0x0F, &0u32.to_le_bytes()));
        out.extend(mcap_record(
            0x02,
            &[
                0u64.to_le_bytes().to_vec(),
                0u64.to_le_bytes().to_vec(),
                0u32.to_le_bytes().to_vec(),
            ]
            .concat(),
        ));
        out.extend_from_slice(b"\x89MCAP0\r\n");
        out
    }
}

fn synthetic_mcap(corrupt_dvl: bool) -> Vec<u8> {
    synthetic_mcap_with(corrupt_dvl, "zstd")
}

fn synthetic_mcap_with(corrupt_dvl: bool, compression: &str) -> Vec<u8> {
    synthetic_mcap_full(corrupt_dvl, compression, None)
}

fn synthetic_mcap_full(corrupt_dvl: bool, compression: &str, corrupt_len: Option<u64>) -> Vec<u8> {
    let mut w = McapWriter::new();
    w.corrupt_len = corrupt_len;
    let chan = |w: &mut McapWriter, topic: &str, ty: &str, def: String| w.channel(topic, ty, def);
    let cmd = chan(&mut w, "/desistek_saga/cmd_vel", "geometry_msgs/msg/Twist", twist_def());
    let dvl = chan(
        &mut w,
        "/desistek_saga/dvl",
        "uuv_sensor_ros_plugins_msgs/msg/DVL",
        format!("std_msgs/Header header\ngeometry_msgs/Vector3 velocity\nfloat64[9] velocity_covariance\nfloat64 altitude\n{}{}", ros2_header_defs(), vector3_def()),
    );
    let range_def2 = format!("std_msgs/Header header\nuint8 ULTRASOUND=0\nuint8 radiation_type\nfloat32 field_of_view\nfloat32 min_range\nfloat32 max_range\nfloat32 range\n{}", ros2_header_defs());
    let sonar: Vec<u16> = (0..2)
        .map(|i| {
            chan(
                &mut w,
                &format!("/desistek_saga/dvl_sonar{i}"),
                "sensor_msgs/msg/Range",
                range_def2.clone(),
            )
        })
        .collect();
    let imu = chan(
        &mut w,
        "/desistek_saga/imu",
        "sensor_msgs/msg/Imu",
        format!(
            "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n{}{SEP}\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n{}",
            ros2_header_defs(),
            vector3_def()
        ),
    );
    let gt = chan(
        &mut w,
        "/desistek_saga/pose_gt",
        "nav_msgs/msg/Odometry",
        format!(
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n{}{SEP}\nMSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n{}{SEP}\nMSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n{SEP}\nMSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n{}",
            ros2_header_defs(),
            pose_defs(),
            vector3_def()
        ),
    );
    let mut msgs: Vec<(u16, f64, Vec<u8>)> = Vec::new();
    for t in steps(10.0, 0.1) {
        msgs.push((cmd, t, CdrEnc::new().f64s(&[U, 0.0, 0.0, 0.0, 0.0, 0.0]).0));
    }
    for (k, t) in steps(1.0 / SONAR_PERIOD, 0.42).into_iter().enumerate() {
        let mut e = CdrEnc::new()
            .header(t, "dvl_link")
            .f64s(&[-W_UP, V_LEFT, U])
            .f64s(&[0.0; 9])
            .f64s(&[DEPTH0]);
        if corrupt_dvl && k == 2 {
            e.0.truncate(e.0.len() - 3);
        }
        msgs.push((dvl, t, e.0));
    }
    for t in steps(1.0 / SONAR_PERIOD, 0.16) {
        for (i, &c) in sonar.iter().enumerate() {
            let r = (DEPTH0 + 0.1 * i as f64 - 0.05 * t) as f32;
            msgs.push((
                c,
                t,
                CdrEnc::new()
                    .header(t - SONAR_PERIOD, "sonar")
                    .u8(0)
                    .f32(0.06)
                    .f32(0.55)
                    .f32(81.0)
                    .f32(r)
                    .0,
            ));
        }
    }
    for t in steps(50.0, 0.25) {
        let e = CdrEnc::new()
            .header(t, "imu_link")
            .f64s(&[0.0, 0.0, 0.0, 1.0])
            .f64s(&[0.0; 9])
            .f64s(&[0.0; 3])
            .f64s(&[0.0; 9])
            .f64s(&[0.0, 0.0, 9.8])
            .f64s(&[0.0; 9]);
        msgs.push((imu, t, e.0));
    }
    for t in steps(20.0, 0.26) {
        let e = CdrEnc::new()
            .header(t, "world")
            .str("base_link")
            .f64s(&[U * t, V_LEFT * t, -DEPTH0 + W_UP * t, 0.0, 0.0, 0.0, 1.0])
            .f64s(&[0.0; 36])
            .f64s(&[U, V_LEFT, W_UP, 0.0, 0.0, 0.0])
            .f64s(&[0.0; 36]);
        msgs.push((gt, t, e.0));
    }
    msgs.sort_by(|a, b| a.1.total_cmp(&b.1));
    w.finish(&msgs, compression, 97)
}

#[test]
fn mcap_ros2_imports_like_the_bag() {
    let bytes = synthetic_mcap(false);
    let mut o = ImportOptions::default();
    o.apply_override("ranges", "dvl_sonar0,dvl_sonar1").unwrap();
    // The MCAP has no water current, which the built-in profile expects.
    let e = import::import(&bytes, &o).unwrap_err();
    assert!(e.to_string().contains("/hydrodynamics/current_velocity") && e.to_string().contains("optional=current"), "{e}");
    o.apply_override("optional", "current").unwrap();
    let out = import::import(&bytes, &o).unwrap();
    let (run, rep) = (&out.run, &out.report);
    assert_eq!(rep.format, "mcap");
    assert_eq!(rep.compression, ["zstd"]);
    for c in ["", "lz4"] {
        let other = import::import(&synthetic_mcap_with(false, c), &o).unwrap();
        assert_eq!(other.run, out.run, "compression `{c}`");
    }
    assert_eq!(rep.source_frame, Frame::Enu);
    assert!(
        rep.topics.iter().all(|t| t.md5 == Md5Check::NotApplicable),
        "{:?}",
        rep.topics
    );
    let dvl = stream(&run.dvl_velocity, "dvl");
    for r in &dvl.values {
        assert!(
            (r[0].unwrap() - U).abs() < 1e-12
                && (r[1].unwrap() + V_LEFT).abs() < 1e-12
                && (r[2].unwrap() + W_UP).abs() < 1e-12,
            "{r:?}"
        );
    }
    let ranges = stream(&run.ranges, "ranges");
    assert_eq!(ranges.columns, ["beam0", "beam1"]);
    for (k, &t) in ranges.t.iter().enumerate() {
        assert!(
            (ranges.values[k][0].unwrap() - (DEPTH0 - 0.05 * (t + 0.1))).abs() < 1e-5,
            "k={k}"
        );
    }
    // builtin_interfaces/Time stamps are read: the sonar lag shows in the report.
    let lag = rep
        .topics
        .iter()
        .find(|t| t.topic == "/desistek_saga/dvl_sonar0")
        .unwrap()
        .header_lag_s
        .unwrap();
    assert!((lag - SONAR_PERIOD).abs() < 1e-6, "{lag}");
    let att = stream(&run.attitude, "att");
    assert!(col(att, "yaw")
        .iter()
        .all(|y| (y - std::f64::consts::FRAC_PI_2).abs() < 1e-12));
    let pos = stream(&run.ground_truth.as_ref().unwrap().position, "gt");
    let (y, z) = (col(pos, "y"), col(pos, "z"));
    let n = pos.len() - 1;
    assert!(((y[n] - y[0]) / (pos.t[n] - pos.t[0]) - U).abs() < 1e-6);
    assert!(z.iter().all(|&z| z > 4.9));
    assert!(rep.notes.iter().any(|n| n.contains("no water current")));

    // A truncated CDR message names the topic and message.
    match import::import(&synthetic_mcap(true), &o).unwrap_err() {
        ImportError::Decode {
            topic,
            index,
            chunk_offset,
            ..
        } => {
            assert_eq!((topic.as_str(), index), ("/desistek_saga/dvl", 2));
            assert!(chunk_offset.is_some());
        }
        e => panic!("{e}"),
    }
}

#[test]
fn damaged_mcap_files_are_errors_not_panics() {
    let b = synthetic_mcap(false);
    let mut o = ImportOptions::default();
    o.apply_overrides([("ranges", "dvl_sonar0"), ("optional", "current")]).unwrap();
    assert!(import::import(&b, &o).is_ok(), "the undamaged file imports");
    let step = (b.len() / 300).max(1);
    for cut in (0..b.len()).step_by(step) {
        assert!(import::import(&b[..cut], &o).is_err(), "cut at {cut} of {}", b.len());
    }
    let mut s = 0x9e3779b97f4a7c15u64;
    for _ in 0..300 {
        let mut d = b.clone();
        for _ in 0..4 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let pos = (s >> 11) as usize % d.len();
            d[pos] ^= 1 << ((s >> 3) % 8);
        }
        if let Ok(out) = import::import(&d, &o) {
            assert!(out.run.validate().is_ok());
        }
    }
}

/// A record length inside a chunk that is wrong (near 2⁶⁴, 1 TiB, past the 256 MiB chunk
/// limit, or a few bytes too long, so that the next length is read from message bytes) is an
/// error naming the chunk, with every compression, and never an allocation of that length: the
/// `mcap` crate's own `MessageStream` aborts the process on the zstd cases (mcap.rs explains).
#[test]
fn a_corrupt_length_inside_a_chunk_is_an_error() {
    let mut o = ImportOptions::default();
    o.apply_overrides([("ranges", "dvl_sonar0"), ("optional", "current")]).unwrap();
    // The first record is a `cmd_vel` message: 2 + 4 + 8 + 8 header bytes and 52 of CDR.
    let true_len = 74u64;
    for compression in ["", "lz4", "zstd"] {
        assert!(import::import(&synthetic_mcap_full(false, compression, Some(true_len)), &o).is_ok(), "`{compression}`: the true length imports");
        for bad in [u64::MAX - 600, 1 << 40, 300 << 20, true_len + 51] {
            let e = import::import(&synthetic_mcap_full(false, compression, Some(bad)), &o).unwrap_err();
            assert_eq!(e.code(), "import.corrupt", "`{compression}`, length {bad}: {e}");
            assert!(e.to_string().contains("MCAP chunk"), "`{compression}`, length {bad}: {e}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Another vehicle, described by a profile file: a standard body-frame DVL.

fn twist_with_covariance_stamped_def() -> String {
    format!(
        "Header header\nTwistWithCovariance twist\n\n{}{SEP}\nMSG: geometry_msgs/TwistWithCovariance\n\nTwist twist\n\nfloat64[36] covariance\n\n{SEP}\nMSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n\n{}",
        header_def(),
        vector3_def()
    )
}

/// A 5 s recording of the worked example's vehicle (`docs/profiles/standard-body-dvl.toml`):
/// `/auv/cmd_vel`, `/auv/dvl/twist` = (0.9, 0.05, −0.1) m/s in FLU, `/auv/imu/data` level and
/// heading along ENU x, `/auv/altimeter` 4 m; no ground truth, no current.
fn standard_dvl_bag() -> Vec<u8> {
    let mut w = BagWriter::new();
    let cmd = w.conn("/auv/cmd_vel", "geometry_msgs/Twist", MD5_TWIST, twist_def());
    let dvl = w.conn("/auv/dvl/twist", "geometry_msgs/TwistWithCovarianceStamped", "8927a1a12fb2607ceea095b2dc440a96", twist_with_covariance_stamped_def());
    let imu = w.conn("/auv/imu/data", "sensor_msgs/Imu", MD5_IMU, imu_def());
    let alt = w.conn("/auv/altimeter", "sensor_msgs/Range", MD5_RANGE, range_def());
    for (k, t) in steps(5.0, 0.0).into_iter().enumerate() {
        w.msg(cmd, t, Enc::default().f64s(&[0.9, 0.0, 0.0, 0.0, 0.0, 0.0]).0);
        let twist = Enc::default().header(k as u32, t, "base_link").f64s(&[0.9, 0.05, -0.1, 0.0, 0.0, 0.0]).f64s(&[0.0; 36]);
        w.msg(dvl, t + 0.01, twist.0);
        let level = Enc::default().header(k as u32, t, "base_link").f64s(&[0.0, 0.0, 0.0, 1.0]).f64s(&[0.0; 9]).f64s(&[0.0; 3]).f64s(&[0.0; 9]).f64s(&[0.0; 3]).f64s(&[0.0; 9]);
        w.msg(imu, t + 0.02, level.0);
        let range = Enc::default().header(k as u32, t, "altimeter").u8(0).f32(0.1).f32(0.3).f32(50.0).f32(4.0);
        w.msg(alt, t + 0.03, range.0);
    }
    w.write(Compression::None, 1)
}

#[test]
fn a_standard_body_frame_dvl_imports_with_its_profile() {
    let profile = include_str!("../../docs/profiles/standard-body-dvl.toml");
    let bag = standard_dvl_bag();
    let mut o = ImportOptions::default();
    o.apply_override("profile", profile).unwrap();
    let out = import::import(&bag, &o).unwrap();
    // (0.9, 0.05, −0.1) in FLU is (0.9, −0.05, 0.1) in the NED run's FRD body.
    let v = stream(&out.run.dvl_velocity, "dvl");
    for row in &v.values {
        let r: Vec<f64> = row.iter().map(|x| x.unwrap()).collect();
        assert!((r[0] - 0.9).abs() < 1e-12 && (r[1] + 0.05).abs() < 1e-12 && (r[2] - 0.1).abs() < 1e-12, "{r:?}");
    }
    // The altimeter looks straight down: FRD +z.
    assert_eq!(out.run.beam_directions.as_deref(), Some(&[[0.0, 0.0, 1.0]][..]));
    assert_eq!(col(stream(&out.run.ranges, "ranges"), "beam0")[0], 4.0);
    let yaw = col(stream(&out.run.attitude, "attitude"), "yaw");
    assert!(yaw.iter().all(|y| (y - std::f64::consts::FRAC_PI_2).abs() < 1e-12), "heading along ENU x is NED yaw π/2");
    let rep = &out.report;
    assert_eq!(rep.profile, "standard_body_dvl");
    let status = |role: &str| rep.roles.iter().find(|r| r.role == role).unwrap().status;
    assert_eq!(status("dvl"), import::RoleStatus::Imported);
    assert_eq!(status("ranges"), import::RoleStatus::Imported);
    assert_eq!(status("ground_truth"), import::RoleStatus::NotConfigured);
    assert_eq!(status("current"), import::RoleStatus::NotConfigured);
    assert!(rep.notes.iter().all(|n| !n.contains("md5sum")), "{:?}", rep.notes);
    assert!(out.run.description.as_deref().unwrap().contains("vehicle profile `standard_body_dvl`"));

    // The same bag with the built-in profile is refused, naming the role and the topic looked for.
    let e = import::import(&bag, &ImportOptions::default()).unwrap_err();
    assert_eq!(e.code(), "import.missing_topic");
    // With the rotation of the built-in DVL the same velocity would be silently wrong: the
    // profile's rotation is what makes it right.
    let mut saga_rotation = o.clone();
    saga_rotation.apply_override("dvl_to_body", "[[0,0,1],[0,-1,0],[1,0,0]]").unwrap();
    let wrong = import::import(&bag, &saga_rotation).unwrap();
    assert!((col(stream(&wrong.run.dvl_velocity, "dvl"), "u")[0] - 0.9).abs() > 0.5);

    // A JSON profile is the same profile.
    let json = r#"{"name": "standard_body_dvl", "body": "flu",
        "topics": {"namespace": "/auv", "input": "velocity_command", "velocity_command": "cmd_vel", "dvl": "dvl/twist", "ranges": ["altimeter"], "attitude": "imu/data"},
        "dvl": {"rotation": [[1,0,0],[0,1,0],[0,0,1]]}, "beams": [{"direction": [0, 0, -1]}]}"#;
    let mut oj = ImportOptions::default();
    oj.apply_override("profile", json).unwrap();
    assert_eq!(import::import(&bag, &oj).unwrap().run, out.run);
}

/// The committed fixtures written by rosbags (`server/tests/fixtures/make_fixtures.py`): the
/// worked example's vehicle as a ROS 1 bag, a ROS 2 MCAP bag and a ROS 2 sqlite3 bag (with its
/// message definitions), standard message definitions.
#[test]
fn fixtures_written_by_rosbags_import_with_the_standard_dvl_profile() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut o = ImportOptions::default();
    o.apply_override("profile", include_str!("../../docs/profiles/standard-body-dvl.toml")).unwrap();
    let ros1 = import::import(&std::fs::read(dir.join("standard_dvl.bag")).unwrap(), &o).unwrap();
    let ros2 = import::import(&std::fs::read(dir.join("standard_dvl_ros2/standard_dvl_ros2.mcap")).unwrap(), &o).unwrap();
    let db3 = import::import(&std::fs::read(dir.join("standard_dvl_db3/standard_dvl_db3.db3")).unwrap(), &o).unwrap();
    assert_eq!(db3.report.format, "ros2-sqlite3");
    for (what, out) in [("ROS 1 bag", &ros1), ("ROS 2 MCAP", &ros2), ("ROS 2 sqlite3", &db3)] {
        let v = stream(&out.run.dvl_velocity, "dvl");
        assert_eq!(v.len(), 30, "{what}");
        for row in &v.values {
            let r: Vec<f64> = row.iter().map(|x| x.unwrap()).collect();
            assert!((r[0] - 0.9).abs() < 1e-12 && (r[1] + 0.05).abs() < 1e-12 && (r[2] - 0.1).abs() < 1e-12, "{what}: {r:?}");
        }
        let ranges = col(stream(&out.run.ranges, "ranges"), "beam0");
        for (k, r) in ranges.iter().enumerate() {
            assert!((r - (4.0 - 0.01 * k as f64)).abs() < 1e-6, "{what}: range {k} = {r}");
        }
        assert_eq!(out.run.beam_directions.as_deref(), Some(&[[0.0, 0.0, 1.0]][..]), "{what}");
        assert_eq!(col(stream(&out.run.inputs, "inputs"), "surge"), vec![0.9; 30], "{what}");
        let yaw = col(stream(&out.run.attitude, "attitude"), "yaw");
        assert!(yaw.iter().all(|y| (y - std::f64::consts::FRAC_PI_2).abs() < 1e-12), "{what}");
        let imported: Vec<&str> = out.report.roles.iter().filter(|r| r.status == import::RoleStatus::Imported).map(|r| r.role.as_str()).collect();
        assert_eq!(imported, ["velocity_command", "dvl", "ranges", "attitude"], "{what}");
        assert!(out.report.topics.iter().all(|t| t.md5 != Md5Check::Mismatch), "{what}: {:?}", out.report.topics);
    }
    // The three containers hold the same recording: the same run but for the description.
    let strip = |r: &Run| Run { description: None, ..r.clone() };
    assert_eq!(strip(&ros1.run), strip(&ros2.run));
    assert_eq!(strip(&db3.run), strip(&ros2.run));
}

/// The readers keep the bytes only of the topics a role uses (issue #15: memory bounded by the
/// streams kept); the other topics' messages stay, with their times, for the report.
#[test]
fn readers_keep_only_the_bytes_of_the_topics_in_use() {
    let keep: std::collections::BTreeSet<String> = ["desistek_saga/dvl".to_string()].into();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let ros1 = bag(&Synthetic::default(), Compression::Lz4, 3);
    let all = import::bag::read_ros1(&ros1, None).unwrap();
    let some = import::bag::read_ros1(&ros1, Some(&keep)).unwrap();
    let mcap = synthetic_mcap(false);
    let all_m = import::mcap::read_mcap(&mcap, None).unwrap();
    let some_m = import::mcap::read_mcap(&mcap, Some(&keep)).unwrap();
    let db3 = std::fs::read(dir.join("standard_dvl_db3/standard_dvl_db3.db3")).unwrap();
    let keep_db3: std::collections::BTreeSet<String> = ["auv/altimeter".to_string()].into();
    let all_d = import::db3::read_db3(&db3, None).unwrap();
    let some_d = import::db3::read_db3(&db3, Some(&keep_db3)).unwrap();
    for (what, all, some, kept) in [("ros1", &all, &some, "/desistek_saga/dvl"), ("mcap", &all_m, &some_m, "/desistek_saga/dvl"), ("db3", &all_d, &some_d, "/auv/altimeter")] {
        assert_eq!(all.messages.len(), some.messages.len(), "{what}: every message is still counted");
        let topic = |raw: &import::bag::RawBag, conn: u32| raw.connections.iter().find(|c| c.id == conn).unwrap().topic.clone();
        let mut kept_n = 0;
        for (a, s) in all.messages.iter().zip(&some.messages) {
            assert_eq!((a.conn, a.time_ns), (s.conn, s.time_ns), "{what}");
            if topic(some, s.conn) == kept {
                assert_eq!(a.data, s.data, "{what}");
                kept_n += 1;
            } else {
                assert!(s.data.is_empty() && !a.data.is_empty(), "{what}: {} dropped", topic(some, s.conn));
            }
        }
        assert!(kept_n > 0, "{what}");
    }
}

// ---------------------------------------------------------------------------------------------
// The DVL's lever arm (issue #15): a DVL measures the velocity of the point where it sits, so
// the body origin's is v_o = R·v_dvl − ω × r. A recording made to that model, with every term
// known in closed form: the body origin's velocity and the body rate are linear in time (so the
// IMU rate interpolated to the DVL's times is exact), the DVL sits off the origin on all three
// axes and is turned 30° about the body's z axis.

/// Body origin's velocity, FLU, m/s, at bag time t.
fn lever_v_origin(t: f64) -> [f64; 3] {
    [0.9 + 0.02 * t, 0.05, -0.1 + 0.01 * t]
}
/// Body rate, FLU, rad/s (a turn to port of 0.3 rad/s slowing down, some roll and pitch).
fn lever_omega(t: f64) -> [f64; 3] {
    [0.01, -0.02 + 0.004 * t, 0.3 - 0.02 * t]
}
/// The DVL's position, FLU, m: 0.6 m ahead, 0.1 m to starboard, 0.25 m below the origin.
const LEVER_ARM_FLU: [f64; 3] = [0.6, -0.1, -0.25];
const LEVER_YAW: f64 = std::f64::consts::FRAC_PI_6;
/// The IMU stops at this time; the DVL records on to 5 s.
const LEVER_IMU_END: f64 = 4.0;

fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The profile: FLU, the DVL turned by `LEVER_YAW` (rows: DVL → body) at `LEVER_ARM_FLU`.
fn lever_profile(lever_arm: bool) -> String {
    let (c, s) = (LEVER_YAW.cos(), LEVER_YAW.sin());
    let arm = if lever_arm { format!("lever_arm = {LEVER_ARM_FLU:?}\n") } else { String::new() };
    format!(
        "name = \"lever\"\nbody = \"flu\"\n[topics]\nnamespace = \"/auv\"\ninput = \"velocity_command\"\nvelocity_command = \"cmd_vel\"\ndvl = \"dvl/twist\"\nattitude = \"imu/data\"\n[dvl]\nrotation = [[{c}, {}, 0.0], [{s}, {c}, 0.0], [0.0, 0.0, 1.0]]\n{arm}",
        -s
    )
}

/// 5 s: `cmd_vel` at 10 Hz; the IMU (level, heading along ENU x, rate `lever_omega`) at 50 Hz
/// from 0.013 s to `LEVER_IMU_END`; the DVL at 7 Hz from 0.031 s, so that its times fall between
/// the IMU's, reporting in its own frame the velocity of the point where it sits.
fn lever_arm_bag() -> Vec<u8> {
    let mut w = BagWriter::new();
    let cmd = w.conn("/auv/cmd_vel", "geometry_msgs/Twist", MD5_TWIST, twist_def());
    let dvl = w.conn("/auv/dvl/twist", "geometry_msgs/TwistWithCovarianceStamped", "8927a1a12fb2607ceea095b2dc440a96", twist_with_covariance_stamped_def());
    let imu = w.conn("/auv/imu/data", "sensor_msgs/Imu", MD5_IMU, imu_def());
    for t in (0..50).map(|k| k as f64 * 0.1) {
        w.msg(cmd, t, Enc::default().f64s(&[0.9, 0.0, 0.0, 0.0, 0.0, 0.0]).0);
    }
    for (k, t) in (0..).map(|k| 0.013 + k as f64 * 0.02).take_while(|t| *t <= LEVER_IMU_END).enumerate() {
        let m = Enc::default().header(k as u32, t, "base_link").f64s(&[0.0, 0.0, 0.0, 1.0]).f64s(&[0.0; 9]).f64s(&lever_omega(t)).f64s(&[0.0; 9]).f64s(&[0.0; 3]).f64s(&[0.0; 9]);
        w.msg(imu, t, m.0);
    }
    let (c, s) = (LEVER_YAW.cos(), LEVER_YAW.sin());
    for (k, t) in (0..).map(|k| 0.031 + k as f64 / 7.0).take_while(|t| *t < 5.0).enumerate() {
        // Velocity of the DVL's point, FLU body, then in the DVL's frame (Rᵀ, R = yaw by 30°).
        let (vo, wr) = (lever_v_origin(t), cross3(lever_omega(t), LEVER_ARM_FLU));
        let vp = [vo[0] + wr[0], vo[1] + wr[1], vo[2] + wr[2]];
        let v_dvl = [c * vp[0] + s * vp[1], -s * vp[0] + c * vp[1], vp[2]];
        let twist = Enc::default().header(k as u32, t, "dvl_link").f64s(&v_dvl).f64s(&[0.0; 3]).f64s(&[0.0; 36]);
        w.msg(dvl, t, twist.0);
    }
    w.write(Compression::None, 2)
}

#[test]
fn the_dvl_lever_arm_moves_its_velocity_to_the_body_origin() {
    let bag = lever_arm_bag();
    let import_with = |profile: &str, time: TimeSource| {
        let mut o = ImportOptions::default();
        o.apply_override("profile", profile).unwrap();
        o.time = time;
        import::import(&bag, &o).unwrap()
    };
    for time in [TimeSource::Record, TimeSource::Header] {
        let out = import_with(&lever_profile(true), time);
        let v = stream(&out.run.dvl_velocity, "dvl");
        assert_eq!(v.len(), 35, "{time:?}");
        let (mut inside, mut beyond) = (0, 0);
        for (t, row) in v.t.iter().zip(&v.values) {
            if *t > LEVER_IMU_END + 0.02 {
                // More than one IMU period after its last sample: no body rate, so no velocity.
                assert!(row.iter().all(Option::is_none), "{time:?} t = {t}: {row:?}");
                beyond += 1;
                continue;
            }
            // The body origin's velocity, FLU → the NED run's FRD body: y and z flip.
            let vo = lever_v_origin(*t);
            let want = [vo[0], -vo[1], -vo[2]];
            let got: Vec<f64> = row.iter().map(|x| x.unwrap()).collect();
            for i in 0..3 {
                assert!((got[i] - want[i]).abs() < 1e-9, "{time:?} t = {t}: {got:?} vs {want:?}");
            }
            inside += 1;
        }
        assert_eq!((inside, beyond), (28, 7), "{time:?}");
        let flags = flags(&out.report, "dvl_velocity", "u");
        assert_eq!(flags.unmatched, 7, "{time:?}");
        // The attitude stream is still there (its messages are decoded once, for both).
        assert_eq!(stream(&out.run.attitude, "attitude").len(), 200, "{time:?}");
    }

    // Without the lever arm the same recording gives the velocity at the sensor, wrong here by
    // |ω × r| ≈ 3–19 cm/s: the correction is not a rounding matter.
    let at_sensor = import_with(&lever_profile(false), TimeSource::Record);
    let v = stream(&at_sensor.run.dvl_velocity, "dvl");
    let u = col(v, "u");
    let worst = v.t.iter().zip(&u).map(|(t, u)| (u - lever_v_origin(*t)[0]).abs()).fold(0.0, f64::max);
    assert!(worst > 0.02, "the surge at the sensor differs from the origin's by {worst}");

    // The same lever arm given as an override, in FRD (y and z flip from FLU), is the same run.
    let mut o = ImportOptions::default();
    o.apply_override("profile", &lever_profile(false)).unwrap();
    o.apply_override("dvl_lever_arm", "[0.6, 0.1, 0.25]").unwrap();
    assert_eq!(import::import(&bag, &o).unwrap().run, import_with(&lever_profile(true), TimeSource::Record).run);

    // A lever arm needs the body rate: without an attitude topic, or with one that has no
    // angular_velocity, the import fails naming what is missing.
    let mut no_imu = o.clone();
    no_imu.apply_override("attitude", "none").unwrap();
    let e = import::import(&bag, &no_imu).unwrap_err();
    assert_eq!(e.field().as_deref(), Some("sensors.dvl_lever_arm"), "{e}");
    assert!(e.to_string().contains("angular rate"), "{e}");
    let mut pose_as_imu = o.clone();
    pose_as_imu.apply_override("attitude", "cmd_vel").unwrap();
    let e = import::import(&bag, &pose_as_imu).unwrap_err();
    assert!(e.to_string().contains("angular_velocity"), "{e}");
    // And a lever arm that is no position is refused, naming the field.
    assert_eq!(o.apply_override("dvl_lever_arm", "[600, 0, 0]").unwrap_err().field().as_deref(), Some("sensors.dvl_lever_arm"));
    assert_eq!(o.apply_override("dvl_lever_arm", "0.6").unwrap_err().field().as_deref(), Some("sensors.dvl_lever_arm"));
}
