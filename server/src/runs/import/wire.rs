//! The ROS1 wire format (little-endian, strings and variable arrays with a u32 length prefix,
//! fixed arrays without) decoded into a dynamic [`Value`] from a resolved [`Schema`].

use std::sync::Arc;

use super::msgdef::{ArrayKind, FieldKind, Primitive, Schema};

/// Arrays of zero-sized elements (empty messages) longer than this are rejected.
const MAX_ZERO_SIZE_ARRAY: u64 = 1 << 16;

/// A decoded ROS value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Bool(bool),
    Int(i64),
    UInt(u64),
    /// float32 and float64 (float32 widened exactly).
    Float(f64),
    String(String),
    /// `time`: seconds and nanoseconds since the epoch (or since the simulator's start).
    Time {
        sec: u32,
        nsec: u32,
    },
    /// `duration`.
    Duration {
        sec: i32,
        nsec: i32,
    },
    Array(Vec<Value>),
    Message(Message),
}

/// A decoded message: field values in definition order.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    /// The message type, `pkg/Type`.
    pub type_name: Arc<str>,
    names: Arc<[String]>,
    values: Vec<Value>,
}

impl Message {
    /// The value of field `name`.
    pub fn field(&self, name: &str) -> Option<&Value> {
        self.names.iter().position(|n| n == name).map(|i| &self.values[i])
    }

    /// Field names in definition order.
    pub fn field_names(&self) -> &[String] {
        &self.names
    }
}

impl Value {
    /// Look a value up by path: `velocity.z`, `header.stamp`, `beams[0].range`, `ranges[2]`.
    pub fn get(&self, path: &str) -> Option<&Value> {
        let mut cur = self;
        if path.is_empty() {
            return Some(cur);
        }
        for part in path.split('.') {
            let (name, mut rest) = match part.find('[') {
                Some(i) => (&part[..i], &part[i..]),
                None => (part, ""),
            };
            if !name.is_empty() {
                cur = match cur {
                    Value::Message(m) => m.field(name)?,
                    _ => return None,
                };
            }
            while let Some(r) = rest.strip_prefix('[') {
                let close = r.find(']')?;
                let idx: usize = r[..close].parse().ok()?;
                cur = match cur {
                    Value::Array(a) => a.get(idx)?,
                    _ => return None,
                };
                rest = &r[close + 1..];
            }
            if !rest.is_empty() {
                return None;
            }
        }
        Some(cur)
    }

    /// A numeric value as f64 (`time`/`duration` in seconds, bool as 0/1).
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Bool(b) => Some(if b { 1.0 } else { 0.0 }),
            Value::Int(i) => Some(i as f64),
            Value::UInt(u) => Some(u as f64),
            Value::Float(f) => Some(f),
            Value::Time { sec, nsec } => Some(sec as f64 + nsec as f64 * 1e-9),
            Value::Duration { sec, nsec } => Some(sec as f64 + nsec as f64 * 1e-9),
            _ => None,
        }
    }

    /// A string value.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// The message, if this is one.
    pub fn as_message(&self) -> Option<&Message> {
        match self {
            Value::Message(m) => Some(m),
            _ => None,
        }
    }

    /// `get(path)` then `as_f64`.
    pub fn f64_at(&self, path: &str) -> Option<f64> {
        self.get(path).and_then(Value::as_f64)
    }
}

/// Why a message could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DecodeError {
    /// Path of the field being decoded (`beams[2].pose.header.frame_id`), empty for the message.
    pub field: String,
    /// Byte offset within the message data.
    pub offset: usize,
    pub reason: String,
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.field.is_empty() {
            write!(f, "at byte {} of the message: {}", self.offset, self.reason)
        } else {
            write!(
                f,
                "field `{}` at byte {} of the message: {}",
                self.field, self.offset, self.reason
            )
        }
    }
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let left = self.data.len() - self.pos;
        if n > left {
            return Err(format!(
                "needs {n} bytes but only {left} are left (message truncated or layout mismatch)"
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn left(&self) -> usize {
        self.data.len() - self.pos
    }
}

fn err(path: &[String], offset: usize, reason: String) -> DecodeError {
    DecodeError {
        field: join_path(path),
        offset,
        reason,
    }
}

fn join_path(path: &[String]) -> String {
    let mut s = String::new();
    for p in path {
        if !s.is_empty() && !p.starts_with('[') {
            s.push('.');
        }
        s.push_str(p);
    }
    s
}

fn primitive(r: &mut Reader<'_>, p: Primitive) -> Result<Value, String> {
    macro_rules! le {
        ($t:ty, $n:expr) => {{
            let b = r.take($n)?;
            let mut a = [0u8; $n];
            a.copy_from_slice(b);
            <$t>::from_le_bytes(a)
        }};
    }
    Ok(match p {
        Primitive::Bool => Value::Bool(le!(u8, 1) != 0),
        Primitive::Int8 => Value::Int(le!(i8, 1) as i64),
        Primitive::UInt8 => Value::UInt(le!(u8, 1) as u64),
        Primitive::Int16 => Value::Int(le!(i16, 2) as i64),
        Primitive::UInt16 => Value::UInt(le!(u16, 2) as u64),
        Primitive::Int32 => Value::Int(le!(i32, 4) as i64),
        Primitive::UInt32 => Value::UInt(le!(u32, 4) as u64),
        Primitive::Int64 => Value::Int(le!(i64, 8)),
        Primitive::UInt64 => Value::UInt(le!(u64, 8)),
        Primitive::Float32 => Value::Float(le!(f32, 4) as f64),
        Primitive::Float64 => Value::Float(le!(f64, 8)),
        Primitive::String => {
            let n = r.u32()? as usize;
            Value::String(String::from_utf8_lossy(r.take(n)?).into_owned())
        }
        Primitive::Time => Value::Time {
            sec: le!(u32, 4),
            nsec: le!(u32, 4),
        },
        Primitive::Duration => Value::Duration {
            sec: le!(i32, 4),
            nsec: le!(i32, 4),
        },
    })
}

fn element(schema: &Schema, r: &mut Reader<'_>, kind: FieldKind, path: &mut Vec<String>) -> Result<Value, DecodeError> {
    match kind {
        FieldKind::Primitive(p) => {
            let at = r.pos;
            primitive(r, p).map_err(|e| err(path, at, e))
        }
        FieldKind::Message(i) => message(schema, r, i, path).map(Value::Message),
    }
}

fn message(schema: &Schema, r: &mut Reader<'_>, ty: usize, path: &mut Vec<String>) -> Result<Message, DecodeError> {
    let t = &schema.types[ty];
    let mut values = Vec::with_capacity(t.fields.len());
    for f in &t.fields {
        path.push(f.name.clone());
        let v = match f.array {
            ArrayKind::Scalar => element(schema, r, f.kind, path)?,
            ArrayKind::Fixed(n) => array(schema, r, f.kind, n as u64, path)?,
            ArrayKind::Variable => {
                let at = r.pos;
                let n = r.u32().map_err(|e| err(path, at, format!("array length: {e}")))?;
                array(schema, r, f.kind, n as u64, path)?
            }
        };
        path.pop();
        values.push(v);
    }
    Ok(Message {
        type_name: Arc::from(t.name.as_str()),
        names: t.field_names.clone(),
        values,
    })
}

fn array(
    schema: &Schema,
    r: &mut Reader<'_>,
    kind: FieldKind,
    n: u64,
    path: &mut Vec<String>,
) -> Result<Value, DecodeError> {
    let elem = match kind {
        FieldKind::Primitive(p) => p.min_wire_size(),
        FieldKind::Message(i) => schema.types[i].min_wire_size,
    } as u64;
    let left = r.left() as u64;
    if (elem == 0 && n > MAX_ZERO_SIZE_ARRAY) || n.saturating_mul(elem) > left {
        return Err(err(
            path,
            r.pos,
            format!(
                "array of {n} elements needs at least {} bytes but only {left} are left",
                n.saturating_mul(elem)
            ),
        ));
    }
    let mut out = Vec::with_capacity(n as usize);
    for k in 0..n {
        path.push(format!("[{k}]"));
        out.push(element(schema, r, kind, path)?);
        path.pop();
    }
    Ok(Value::Array(out))
}

/// Decode one message of the schema's main type. The data must be consumed exactly: trailing
/// bytes mean the stored definition does not describe the data.
pub fn decode(schema: &Schema, data: &[u8]) -> Result<Value, DecodeError> {
    let mut r = Reader { data, pos: 0 };
    let mut path = Vec::new();
    let m = message(schema, &mut r, schema.root, &mut path)?;
    if r.left() != 0 {
        return Err(DecodeError {
            field: String::new(),
            offset: r.pos,
            reason: format!(
                "{} bytes left over after the last field of `{}` (the definition does not match the data)",
                r.left(),
                schema.root_type().name
            ),
        });
    }
    Ok(Value::Message(m))
}

/// CDR (ROS2, XCDR1) reader: primitives aligned to their size from the start of the payload
/// (after the 4-byte encapsulation header), strings as a u32 length including the NUL.
struct Cdr<'a> {
    data: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn align(&mut self, n: usize) -> Result<(), String> {
        let pad = (n - self.pos % n) % n;
        if pad > self.data.len() - self.pos {
            return Err(format!(
                "alignment padding of {pad} bytes runs past the end of the message"
            ));
        }
        self.pos += pad;
        Ok(())
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let left = self.data.len() - self.pos;
        if n > left {
            return Err(format!(
                "needs {n} bytes but only {left} are left (message truncated or layout mismatch)"
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], String> {
        self.align(N)?;
        let b = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(b);
        if !self.little {
            a.reverse();
        }
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.bytes::<4>()?))
    }
}

fn cdr_primitive(r: &mut Cdr<'_>, p: Primitive) -> Result<Value, String> {
    Ok(match p {
        Primitive::Bool => Value::Bool(r.bytes::<1>()?[0] != 0),
        Primitive::Int8 => Value::Int(i8::from_le_bytes(r.bytes::<1>()?) as i64),
        Primitive::UInt8 => Value::UInt(r.bytes::<1>()?[0] as u64),
        Primitive::Int16 => Value::Int(i16::from_le_bytes(r.bytes::<2>()?) as i64),
        Primitive::UInt16 => Value::UInt(u16::from_le_bytes(r.bytes::<2>()?) as u64),
        Primitive::Int32 => Value::Int(i32::from_le_bytes(r.bytes::<4>()?) as i64),
        Primitive::UInt32 => Value::UInt(u32::from_le_bytes(r.bytes::<4>()?) as u64),
        Primitive::Int64 => Value::Int(i64::from_le_bytes(r.bytes::<8>()?)),
        Primitive::UInt64 => Value::UInt(u64::from_le_bytes(r.bytes::<8>()?)),
        Primitive::Float32 => Value::Float(f32::from_le_bytes(r.bytes::<4>()?) as f64),
        Primitive::Float64 => Value::Float(f64::from_le_bytes(r.bytes::<8>()?)),
        Primitive::String => {
            let n = r.u32()? as usize;
            let b = r.take(n)?;
            let b = b.strip_suffix(&[0]).unwrap_or(b);
            Value::String(String::from_utf8_lossy(b).into_owned())
        }
        // ROS2 has no builtin time types (builtin_interfaces/Time is a message); kept for
        // completeness with the ROS1 layout (two 32-bit words).
        Primitive::Time => Value::Time {
            sec: u32::from_le_bytes(r.bytes::<4>()?),
            nsec: u32::from_le_bytes(r.bytes::<4>()?),
        },
        Primitive::Duration => Value::Duration {
            sec: i32::from_le_bytes(r.bytes::<4>()?),
            nsec: i32::from_le_bytes(r.bytes::<4>()?),
        },
    })
}

fn cdr_element(
    schema: &Schema,
    r: &mut Cdr<'_>,
    kind: FieldKind,
    path: &mut Vec<String>,
) -> Result<Value, DecodeError> {
    match kind {
        FieldKind::Primitive(p) => {
            let at = r.pos;
            cdr_primitive(r, p).map_err(|e| err(path, at + 4, e))
        }
        FieldKind::Message(i) => cdr_message(schema, r, i, path).map(Value::Message),
    }
}

fn cdr_array(
    schema: &Schema,
    r: &mut Cdr<'_>,
    kind: FieldKind,
    n: u64,
    path: &mut Vec<String>,
) -> Result<Value, DecodeError> {
    let elem = match kind {
        FieldKind::Primitive(p) => p.min_wire_size(),
        FieldKind::Message(i) => schema.types[i].min_wire_size,
    } as u64;
    let left = (r.data.len() - r.pos) as u64;
    if (elem == 0 && n > MAX_ZERO_SIZE_ARRAY) || n.saturating_mul(elem) > left {
        return Err(err(
            path,
            r.pos + 4,
            format!(
                "array of {n} elements needs at least {} bytes but only {left} are left",
                n.saturating_mul(elem)
            ),
        ));
    }
    let mut out = Vec::with_capacity(n as usize);
    for k in 0..n {
        path.push(format!("[{k}]"));
        out.push(cdr_element(schema, r, kind, path)?);
        path.pop();
    }
    Ok(Value::Array(out))
}

fn cdr_message(schema: &Schema, r: &mut Cdr<'_>, ty: usize, path: &mut Vec<String>) -> Result<Message, DecodeError> {
    let t = &schema.types[ty];
    let mut values = Vec::with_capacity(t.fields.len());
    for f in &t.fields {
        path.push(f.name.clone());
        let v = match f.array {
            ArrayKind::Scalar => cdr_element(schema, r, f.kind, path)?,
            ArrayKind::Fixed(n) => cdr_array(schema, r, f.kind, n as u64, path)?,
            ArrayKind::Variable => {
                let at = r.pos;
                let n = r
                    .u32()
                    .map_err(|e| err(path, at + 4, format!("sequence length: {e}")))?;
                cdr_array(schema, r, f.kind, n as u64, path)?
            }
        };
        path.pop();
        values.push(v);
    }
    Ok(Message {
        type_name: Arc::from(t.name.as_str()),
        names: t.field_names.clone(),
        values,
    })
}

/// Decode one CDR-encoded message (ROS2: a 4-byte encapsulation header, then XCDR1, little- or
/// big-endian). Up to 7 trailing padding bytes are accepted; more mean the schema does not
/// describe the data.
pub fn decode_cdr(schema: &Schema, data: &[u8]) -> Result<Value, DecodeError> {
    if data.len() < 4 {
        return Err(DecodeError {
            field: String::new(),
            offset: 0,
            reason: "shorter than the 4-byte CDR encapsulation header".into(),
        });
    }
    let little = match (data[0], data[1]) {
        (0x00, 0x01) => true,
        (0x00, 0x00) => false,
        (a, b) => {
            return Err(DecodeError {
                field: String::new(),
                offset: 0,
                reason: format!(
                    "unsupported CDR encapsulation {a:#04x} {b:#04x} (expected plain CDR, 0x00 0x00 or 0x00 0x01)"
                ),
            })
        }
    };
    let mut r = Cdr {
        data: &data[4..],
        pos: 0,
        little,
    };
    let mut path = Vec::new();
    let m = cdr_message(schema, &mut r, schema.root, &mut path)?;
    let left = r.data.len() - r.pos;
    if left > 7 {
        return Err(DecodeError {
            field: String::new(),
            offset: r.pos + 4,
            reason: format!(
                "{left} bytes left over after the last field of `{}` (the schema does not match the data)",
                schema.root_type().name
            ),
        });
    }
    Ok(Value::Message(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdr_alignment_strings_sequences_and_endianness() {
        let text = "uint8 a\nfloat64 b\nstring s\nint16[] q\nInner i\n=====\nMSG: p/Inner\nuint8 c\nfloat32 f\n";
        let s = Schema::from_definition_in("p/msg/M", text, super::super::msgdef::Dialect::Ros2).unwrap();
        let mut b = vec![0x00, 0x01, 0, 0];
        b.push(7); // a at 0
        b.extend_from_slice(&[0; 7]); // pad to 8
        b.extend_from_slice(&2.5f64.to_le_bytes()); // b at 8
        b.extend_from_slice(&3u32.to_le_bytes()); // s length incl. NUL, at 16
        b.extend_from_slice(b"hi\0"); // 20..23
        b.push(0); // pad to 24
        b.extend_from_slice(&2u32.to_le_bytes()); // q count at 24
        b.extend_from_slice(&(-1i16).to_le_bytes());
        b.extend_from_slice(&5i16.to_le_bytes()); // ..32
        b.push(9); // i.c at 32
        b.extend_from_slice(&[0; 3]);
        b.extend_from_slice(&1.5f32.to_le_bytes()); // i.f at 36
        let v = decode_cdr(&s, &b).unwrap();
        assert_eq!(v.f64_at("a"), Some(7.0));
        assert_eq!(v.f64_at("b"), Some(2.5));
        assert_eq!(v.get("s").and_then(Value::as_str), Some("hi"));
        assert_eq!(v.f64_at("q[0]"), Some(-1.0));
        assert_eq!(v.f64_at("i.f"), Some(1.5));
        for cut in 4..b.len() {
            assert!(decode_cdr(&s, &b[..cut]).is_err(), "cut {cut}");
        }
        // Big-endian.
        let s2 = Schema::from_definition_in("p/msg/B", "uint16 x\nfloat64 y\n", super::super::msgdef::Dialect::Ros2)
            .unwrap();
        let mut be = vec![0x00, 0x00, 0, 0];
        be.extend_from_slice(&513u16.to_be_bytes());
        be.extend_from_slice(&[0; 6]);
        be.extend_from_slice(&(-4.0f64).to_be_bytes());
        let v = decode_cdr(&s2, &be).unwrap();
        assert_eq!(v.f64_at("x"), Some(513.0));
        assert_eq!(v.f64_at("y"), Some(-4.0));
        assert!(decode_cdr(&s2, &[0x01, 0x00, 0, 0]).is_err());
    }

    fn schema(ty: &str, text: &str) -> Schema {
        Schema::from_definition(ty, text).unwrap()
    }

    fn header_bytes(seq: u32, sec: u32, nsec: u32, frame: &str) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&seq.to_le_bytes());
        b.extend_from_slice(&sec.to_le_bytes());
        b.extend_from_slice(&nsec.to_le_bytes());
        b.extend_from_slice(&(frame.len() as u32).to_le_bytes());
        b.extend_from_slice(frame.as_bytes());
        b
    }

    const HEADER: &str = "=====\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";

    #[test]
    fn decodes_nested_arrays_and_paths() {
        let s = schema(
            "p/Beams",
            &format!("Header header\nBeam[] beams\nfloat32[2] pair\nint16 k\n=====\nMSG: p/Beam\nfloat64 range\nbool ok\n{HEADER}"),
        );
        let mut b = header_bytes(7, 12, 500_000_000, "dvl_link");
        b.extend_from_slice(&2u32.to_le_bytes());
        for (r, ok) in [(4.5f64, 1u8), (-1.0, 0)] {
            b.extend_from_slice(&r.to_le_bytes());
            b.push(ok);
        }
        b.extend_from_slice(&1.5f32.to_le_bytes());
        b.extend_from_slice(&(-2.25f32).to_le_bytes());
        b.extend_from_slice(&(-3i16).to_le_bytes());
        let v = decode(&s, &b).unwrap();
        assert_eq!(v.f64_at("header.seq"), Some(7.0));
        assert_eq!(v.f64_at("header.stamp"), Some(12.5));
        assert_eq!(v.get("header.frame_id").and_then(Value::as_str), Some("dvl_link"));
        assert_eq!(v.f64_at("beams[0].range"), Some(4.5));
        assert_eq!(v.get("beams[1].ok"), Some(&Value::Bool(false)));
        assert_eq!(v.f64_at("pair[1]"), Some(-2.25));
        assert_eq!(v.f64_at("k"), Some(-3.0));
        assert_eq!(v.get("beams[2]"), None);
        assert_eq!(v.get("nope"), None);
        assert_eq!(v.get("k.x"), None);
    }

    #[test]
    fn truncated_and_oversized_data_are_errors_naming_the_field() {
        let s = schema(
            "p/Beams",
            &format!("Header header\nBeam[] beams\n=====\nMSG: p/Beam\nfloat64 range\n{HEADER}"),
        );
        let mut b = header_bytes(1, 2, 3, "f");
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&1.0f64.to_le_bytes());
        let e = decode(&s, &b).unwrap_err();
        assert_eq!(e.field, "beams");
        assert!(e.reason.contains("array of 2"), "{e}");
        b.extend_from_slice(&2.0f64.to_le_bytes());
        assert!(decode(&s, &b).is_ok());
        b.push(0);
        let e = decode(&s, &b).unwrap_err();
        assert!(e.reason.contains("left over"), "{e}");
        // A huge string length inside the header.
        let mut b = header_bytes(1, 2, 3, "");
        let n = b.len();
        b[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode(&s, &b).unwrap_err();
        assert_eq!(e.field, "header.frame_id");
    }

    #[test]
    fn every_truncation_of_a_valid_message_is_an_error() {
        let s = schema(
            "p/M",
            &format!("Header header\nstring[] names\nfloat64[3] v\nduration d\n{HEADER}"),
        );
        let mut b = header_bytes(1, 2, 3, "abc");
        b.extend_from_slice(&2u32.to_le_bytes());
        for n in ["x", "yz"] {
            b.extend_from_slice(&(n.len() as u32).to_le_bytes());
            b.extend_from_slice(n.as_bytes());
        }
        for x in [1.0f64, 2.0, 3.0] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend_from_slice(&(-1i32).to_le_bytes());
        b.extend_from_slice(&5i32.to_le_bytes());
        let v = decode(&s, &b).unwrap();
        assert_eq!(v.get("names[1]").and_then(Value::as_str), Some("yz"));
        assert_eq!(v.f64_at("d"), Some(-1.0 + 5e-9));
        for cut in 0..b.len() {
            assert!(decode(&s, &b[..cut]).is_err(), "cut at {cut}");
        }
    }
}
