//! ROS1 bag (`#ROSBAG V2.0`) records, read through the `rosbag` crate.
//!
//! The crate parses records and decompresses chunks (none, bz2, lz4). Before handing it the
//! bytes, [`read_ros1`] walks the record structure itself (lengths, header fields, the chunk and
//! index sections) because the crate slices with the bag header's `index_pos` unchecked (a
//! truncated file would panic it), allocates a chunk's announced uncompressed size up front, and
//! reports errors without byte offsets. The walk gives every error a byte offset and bounds
//! every allocation; the crate then reads records that are known to be well-formed.
//!
//! The crate opens files only (it memory-maps them), so the bytes are written to a temporary
//! file first.

use std::io::Write;

use rosbag::{ChunkRecord, MessageRecord, RosBag};

use super::error::ImportError;

/// The magic line of a ROS1 bag.
pub const ROSBAG_MAGIC: &[u8] = b"#ROSBAG V2.0\n";
/// Largest uncompressed chunk accepted (rosbag writes 768 KiB chunks by default).
pub const MAX_CHUNK_BYTES: u64 = 512 << 20;

const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// How a connection's messages are serialized.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum MessageEncoding {
    /// ROS1 wire format, definition in ROS1 `.msg` syntax.
    Ros1,
    /// CDR (ROS2), schema in `ros2msg` syntax.
    Cdr,
    /// Something this importer does not decode (the reason says what).
    Unsupported(String),
}

/// One connection (a topic with its type and definition).
#[derive(Clone, Debug, PartialEq)]
pub struct BagConnection {
    pub id: u32,
    pub topic: String,
    /// `pkg/Type`.
    pub type_name: String,
    /// The md5sum the publisher declared (hex).
    pub md5sum: String,
    /// The full `message_definition` text.
    pub definition: String,
    pub caller_id: String,
    pub encoding: MessageEncoding,
}

/// One message as stored: connection, record time, and the serialized bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct BagMessage {
    pub conn: u32,
    /// Record (receive) time, nanoseconds.
    pub time_ns: u64,
    /// Byte offset of the chunk record holding the message (ROS1 bags).
    pub chunk_offset: Option<u64>,
    pub data: Vec<u8>,
}

/// A ROS1 bag's connections and messages (in file order).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RawBag {
    pub connections: Vec<BagConnection>,
    pub messages: Vec<BagMessage>,
    /// Chunk compression kinds seen (`none`, `bz2`, `lz4`).
    pub compression: Vec<String>,
}

struct TopRecord {
    offset: u64,
    op: u8,
    fields: Vec<(String, Vec<u8>)>,
    data_len: u64,
}

impl TopRecord {
    fn field(&self, name: &str) -> Option<&[u8]> {
        self.fields.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_slice())
    }
}

fn u32_at(bytes: &[u8], pos: u64) -> Option<u32> {
    let p = usize::try_from(pos).ok()?;
    let b = bytes.get(p..p.checked_add(4)?)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

fn corrupt(what: &str, offset: u64, detail: impl Into<String>) -> ImportError {
    ImportError::Corrupt {
        what: what.to_string(),
        offset,
        detail: detail.into(),
    }
}

/// Read one record (header + data) at `pos`, not past `end`. `section` names it in errors.
fn read_record(bytes: &[u8], pos: u64, end: u64, section: &str) -> Result<TopRecord, ImportError> {
    let len = bytes.len() as u64;
    let truncated = |what: &str, at: u64, needed: u64| {
        if at + needed > len {
            ImportError::Truncated {
                what: format!("{section} {what}"),
                offset: at,
                needed,
                len,
            }
        } else {
            corrupt(
                &format!("{section} {what}"),
                at,
                format!(
                    "runs {} bytes past the end of its section at byte {end}",
                    at + needed - end
                ),
            )
        }
    };
    if pos + 4 > end {
        return Err(truncated("record header length", pos, 4));
    }
    let hlen = u32_at(bytes, pos).ok_or_else(|| truncated("record header length", pos, 4))? as u64;
    let hstart = pos + 4;
    if hstart + hlen > end {
        return Err(truncated("record header", hstart, hlen));
    }
    let header = &bytes[hstart as usize..(hstart + hlen) as usize];
    let mut fields = Vec::new();
    let mut p = 0usize;
    while p < header.len() {
        let at = hstart + p as u64;
        if p + 4 > header.len() {
            return Err(corrupt(
                &format!("{section} record header"),
                at,
                "a field length runs past the header",
            ));
        }
        let n = u32::from_le_bytes([header[p], header[p + 1], header[p + 2], header[p + 3]]) as usize;
        p += 4;
        if n > header.len() - p {
            return Err(corrupt(
                &format!("{section} record header"),
                at,
                format!("a field of {n} bytes runs past the header"),
            ));
        }
        let f = &header[p..p + n];
        p += n;
        let Some(eq) = f.iter().position(|&b| b == b'=') else {
            return Err(corrupt(&format!("{section} record header"), at, "a field has no `=`"));
        };
        let name = &f[..eq];
        if name.is_empty() || !name.iter().all(|b| (0x20..=0x7e).contains(b)) {
            return Err(corrupt(
                &format!("{section} record header"),
                at,
                "a field name is empty or not printable ASCII",
            ));
        }
        fields.push((String::from_utf8_lossy(name).into_owned(), f[eq + 1..].to_vec()));
    }
    let dpos = hstart + hlen;
    if dpos + 4 > end {
        return Err(truncated("record data length", dpos, 4));
    }
    let dlen = u32_at(bytes, dpos).ok_or_else(|| truncated("record data length", dpos, 4))? as u64;
    if dpos + 4 + dlen > end {
        return Err(truncated("record data", dpos + 4, dlen));
    }
    let op = match fields.iter().find(|(n, _)| n == "op") {
        Some((_, v)) if v.len() == 1 => v[0],
        Some(_) => {
            return Err(corrupt(
                &format!("{section} record header"),
                hstart,
                "the `op` field must be one byte",
            ))
        }
        None => return Err(corrupt(&format!("{section} record header"), hstart, "no `op` field")),
    };
    Ok(TopRecord {
        offset: pos,
        op,
        fields,
        data_len: dlen,
    })
}

fn field_u32(r: &TopRecord, name: &str, what: &str) -> Result<u32, ImportError> {
    match r.field(name) {
        Some(v) if v.len() == 4 => Ok(u32::from_le_bytes([v[0], v[1], v[2], v[3]])),
        Some(_) => Err(corrupt(what, r.offset, format!("field `{name}` must be 4 bytes"))),
        None => Err(corrupt(what, r.offset, format!("no `{name}` field"))),
    }
}

fn field_u64(r: &TopRecord, name: &str, what: &str) -> Result<u64, ImportError> {
    match r.field(name) {
        Some(v) if v.len() == 8 => Ok(u64::from_le_bytes([v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]])),
        Some(_) => Err(corrupt(what, r.offset, format!("field `{name}` must be 8 bytes"))),
        None => Err(corrupt(what, r.offset, format!("no `{name}` field"))),
    }
}

/// Check the bag's structure without decompressing; returns the chunk record offsets in order.
fn check_structure(bytes: &[u8]) -> Result<Vec<u64>, ImportError> {
    let len = bytes.len() as u64;
    if !bytes.starts_with(ROSBAG_MAGIC) {
        return Err(ImportError::UnknownFormat {
            detail: "the file does not start with `#ROSBAG V2.0`".into(),
        });
    }
    let start = ROSBAG_MAGIC.len() as u64;
    let header = read_record(bytes, start, len, "bag header")?;
    if header.op != OP_BAG_HEADER {
        return Err(corrupt(
            "bag header",
            start,
            format!("op {:#04x}, expected the bag header record (0x03)", header.op),
        ));
    }
    let index_pos = field_u64(&header, "index_pos", "bag header")?;
    let conn_count = field_u32(&header, "conn_count", "bag header")?;
    let chunk_count = field_u32(&header, "chunk_count", "bag header")?;
    let chunks_start = record_end(bytes, &header);
    if index_pos == 0 {
        return Err(ImportError::Unindexed);
    }
    if index_pos > len {
        return Err(ImportError::Truncated {
            what: "the index section announced by the bag header".into(),
            offset: index_pos,
            needed: 1,
            len,
        });
    }
    if index_pos < chunks_start {
        return Err(corrupt(
            "bag header",
            start,
            format!("index_pos {index_pos} points before the first record at byte {chunks_start}"),
        ));
    }
    // Chunk section: chunks and their index-data records.
    let mut chunks = Vec::new();
    let mut pos = chunks_start;
    while pos < index_pos {
        let r = read_record(bytes, pos, index_pos, "chunk section")?;
        match r.op {
            OP_CHUNK => {
                let what = "chunk record";
                let size = field_u32(&r, "size", what)? as u64;
                match r.field("compression") {
                    Some(b"none") => {
                        if size != r.data_len {
                            return Err(corrupt(
                                what,
                                r.offset,
                                format!("uncompressed chunk announces {size} bytes but holds {}", r.data_len),
                            ));
                        }
                    }
                    Some(b"bz2") | Some(b"lz4") => {}
                    Some(other) => {
                        return Err(corrupt(
                            what,
                            r.offset,
                            format!("unknown compression `{}`", String::from_utf8_lossy(other)),
                        ))
                    }
                    None => return Err(corrupt(what, r.offset, "no `compression` field")),
                }
                if size > MAX_CHUNK_BYTES {
                    return Err(corrupt(
                        what,
                        r.offset,
                        format!("announces {size} uncompressed bytes (limit {MAX_CHUNK_BYTES})"),
                    ));
                }
                chunks.push(r.offset);
            }
            OP_INDEX_DATA => {
                let ver = field_u32(&r, "ver", "index data record")?;
                let count = field_u32(&r, "count", "index data record")? as u64;
                field_u32(&r, "conn", "index data record")?;
                if ver != 1 || r.data_len != count * 12 {
                    return Err(corrupt(
                        "index data record",
                        r.offset,
                        format!("version {ver} with {count} entries in {} bytes", r.data_len),
                    ));
                }
            }
            op => {
                return Err(corrupt(
                    "chunk section",
                    r.offset,
                    format!("unexpected record op {op:#04x}"),
                ))
            }
        }
        pos = record_end(bytes, &r);
    }
    if chunks.len() as u64 != chunk_count as u64 {
        return Err(corrupt(
            "bag header",
            start,
            format!(
                "announces {chunk_count} chunks, the chunk section holds {}",
                chunks.len()
            ),
        ));
    }
    // Index section: connection and chunk-info records.
    let mut pos = index_pos;
    let mut conns = 0u64;
    let mut chunk_infos = 0u64;
    while pos < len {
        let r = read_record(bytes, pos, len, "index section")?;
        match r.op {
            OP_CONNECTION => conns += 1,
            OP_CHUNK_INFO => {
                chunk_infos += 1;
                let count = field_u32(&r, "count", "chunk info record")? as u64;
                let chunk_pos = field_u64(&r, "chunk_pos", "chunk info record")?;
                if r.data_len != count * 8 {
                    return Err(corrupt(
                        "chunk info record",
                        r.offset,
                        format!("{count} entries in {} bytes", r.data_len),
                    ));
                }
                if !chunks.contains(&chunk_pos) {
                    return Err(corrupt(
                        "chunk info record",
                        r.offset,
                        format!("chunk_pos {chunk_pos} is not the offset of a chunk"),
                    ));
                }
            }
            op => {
                return Err(corrupt(
                    "index section",
                    r.offset,
                    format!("unexpected record op {op:#04x}"),
                ))
            }
        }
        pos = record_end(bytes, &r);
    }
    if chunk_infos != chunks.len() as u64 {
        return Err(ImportError::Truncated {
            what: format!(
                "the index section (has {chunk_infos} of {} chunk info records)",
                chunks.len()
            ),
            offset: len,
            needed: 1,
            len,
        });
    }
    if conns != conn_count as u64 {
        return Err(corrupt(
            "bag header",
            start,
            format!("announces {conn_count} connections, the index section holds {conns}"),
        ));
    }
    Ok(chunks)
}

fn record_end(bytes: &[u8], r: &TopRecord) -> u64 {
    let hlen = u32_at(bytes, r.offset).unwrap_or(0) as u64;
    r.offset + 4 + hlen + 4 + r.data_len
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Which topics' message bytes a reader keeps: topic names without the leading `/`; `None`
/// keeps every topic's. Messages of the other topics keep their connection and record time (the
/// report counts them) but not their bytes, so an import's memory grows with the streams it
/// uses, not with the camera frames beside them.
pub type TopicFilter<'a> = Option<&'a std::collections::BTreeSet<String>>;

/// Whether `filter` keeps the bytes of `topic`'s messages.
pub fn keeps(filter: TopicFilter<'_>, topic: &str) -> bool {
    filter.is_none_or(|f| f.contains(topic.trim_start_matches('/')))
}

/// Read a ROS1 bag's connections and messages (the bytes of the topics `filter` keeps).
pub fn read_ros1(bytes: &[u8], filter: TopicFilter<'_>) -> Result<RawBag, ImportError> {
    let chunk_offsets = check_structure(bytes)?;
    let mut file =
        tempfile::NamedTempFile::new().map_err(|e| ImportError::Io(format!("creating a temporary file: {e}")))?;
    file.write_all(bytes)
        .and_then(|_| file.flush())
        .map_err(|e| ImportError::Io(format!("writing a temporary file: {e}")))?;
    let bag = RosBag::new(file.path()).map_err(|e| corrupt("bag header", 0, e.to_string()))?;

    let mut out = RawBag::default();
    let mut kept: std::collections::HashMap<u32, bool> = std::collections::HashMap::new();
    let mut chunk_index = 0usize;
    for record in bag.chunk_records() {
        let offset = chunk_offsets.get(chunk_index).copied().unwrap_or(0);
        let record = record.map_err(|e| corrupt("chunk section record", offset, e.to_string()))?;
        let ChunkRecord::Chunk(chunk) = record else { continue };
        chunk_index += 1;
        let kind = match chunk.compression {
            rosbag::record_types::Compression::Bzip2 => "bz2",
            rosbag::record_types::Compression::Lz4 => "lz4",
            _ => "none",
        };
        if !out.compression.iter().any(|c| c == kind) {
            out.compression.push(kind.to_string());
        }
        for msg in chunk.messages() {
            let msg = msg.map_err(|e| corrupt("record inside the chunk", offset, e.to_string()))?;
            match msg {
                MessageRecord::Connection(c) => {
                    let conn = BagConnection {
                        id: c.id,
                        topic: c.topic.to_string(),
                        type_name: c.tp.to_string(),
                        md5sum: hex(&c.md5sum),
                        definition: c.message_definition.to_string(),
                        caller_id: c.caller_id.to_string(),
                        encoding: MessageEncoding::Ros1,
                    };
                    match out.connections.iter().find(|k| k.id == conn.id) {
                        Some(k) if k.topic != conn.topic || k.type_name != conn.type_name => {
                            return Err(corrupt(
                                "connection record",
                                offset,
                                format!(
                                    "connection {} is declared twice, for `{}` and `{}`",
                                    conn.id, k.topic, conn.topic
                                ),
                            ))
                        }
                        Some(_) => {}
                        None => {
                            kept.insert(conn.id, keeps(filter, &conn.topic));
                            out.connections.push(conn)
                        }
                    }
                }
                MessageRecord::MessageData(m) => {
                    let keep = kept.get(&m.conn_id).copied().unwrap_or(true);
                    out.messages.push(BagMessage {
                        conn: m.conn_id,
                        time_ns: m.time,
                        chunk_offset: Some(offset),
                        data: if keep { m.data.to_vec() } else { Vec::new() },
                    });
                }
            }
        }
    }
    if chunk_index != chunk_offsets.len() {
        return Err(corrupt(
            "chunk section",
            chunk_offsets.get(chunk_index).copied().unwrap_or(0),
            "the bag reader found fewer chunks than the structure check",
        ));
    }
    if let Some(m) = out
        .messages
        .iter()
        .find(|m| !out.connections.iter().any(|c| c.id == m.conn))
    {
        return Err(corrupt(
            "message data record",
            m.chunk_offset.unwrap_or(0),
            format!("refers to connection {}, which has no connection record", m.conn),
        ));
    }
    Ok(out)
}
