//! MCAP files (ROS2 recordings): records, chunks (none, lz4, zstd; CRC-checked) and channels.
//!
//! The record layer is read here, not through the `mcap` crate. Measured again with mcap 0.26
//! (issue #15): its `MessageStream` still reserves a record's announced size inside a chunk, so a
//! zstd chunk whose first record's length is off by a few bytes reads the next length from
//! message bytes and aborts the process ("memory allocation of 1099511627785 bytes failed",
//! SIGABRT). Its sans-I/O `LinearReader` with a record-length limit reads such files safely, and
//! a reader on it is written (`docs/experiments/issue15-mcap-crate.patch`), but the crate's
//! `binrw_derive` turns on `proc-macro2/span-locations` and more `syn` features, which rebuilds
//! every proc macro and everything after it in the workspace: not landed in a session's last hour
//! (`docs/experiments/README.md`). Here every length is checked against the bytes that are there,
//! decompression is bounded by the chunk's announced size (itself bounded), and errors carry
//! byte offsets. Messages on channels with `cdr` encoding and a `ros2msg` schema are decoded
//! later from the schema text ([`super::msgdef::Dialect::Ros2`], [`super::wire::decode_cdr`]);
//! other encodings are kept as unsupported and fail an import only when a role needs them.

use std::collections::BTreeMap;
use std::io::Read;

use super::bag::{BagConnection, BagMessage, MessageEncoding, RawBag};
use super::error::ImportError;

/// Largest uncompressed chunk accepted.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;

fn corrupt(what: &str, offset: u64, detail: impl Into<String>) -> ImportError {
    ImportError::Corrupt {
        what: what.into(),
        offset,
        detail: detail.into(),
    }
}

/// A bounds-checked little-endian reader over one record's content; `base` is its file offset.
struct Fields<'a> {
    b: &'a [u8],
    pos: usize,
    base: u64,
    what: &'static str,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ImportError> {
        if n > self.b.len() - self.pos {
            return Err(corrupt(
                self.what,
                self.base + self.pos as u64,
                format!("a field of {n} bytes runs past the end of the record"),
            ));
        }
        let s = &self.b[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u16(&mut self) -> Result<u16, ImportError> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Result<u32, ImportError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self) -> Result<u64, ImportError> {
        let s = self.take(8)?;
        Ok(u64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]))
    }
    fn string(&mut self) -> Result<String, ImportError> {
        let n = self.u32()? as usize;
        Ok(String::from_utf8_lossy(self.take(n)?).into_owned())
    }
    fn bytes32(&mut self) -> Result<&'a [u8], ImportError> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    fn rest(&mut self) -> &'a [u8] {
        let s = &self.b[self.pos..];
        self.pos = self.b.len();
        s
    }
}

struct SchemaRec {
    name: String,
    encoding: String,
    data: String,
}

struct State<'f> {
    schemas: BTreeMap<u16, SchemaRec>,
    out: RawBag,
    filter: super::bag::TopicFilter<'f>,
    /// Whether each channel's message bytes are kept.
    kept: BTreeMap<u32, bool>,
}

/// How a channel's messages are decoded: ROS 2 (`cdr` messages, `ros2msg` schemas) or ROS 1
/// inside MCAP (`ros1` messages, `ros1msg` schemas, as `mcap convert` and mcap-ros1-support write
/// them; decoded like a ROS1 bag's). Anything else is kept as unsupported and fails an import
/// only when a role needs it.
fn channel_encoding(message_encoding: &str, schema_encoding: &str) -> MessageEncoding {
    match (message_encoding, schema_encoding) {
        ("cdr", "ros2msg") => MessageEncoding::Cdr,
        ("ros1", "ros1msg") => MessageEncoding::Ros1,
        ("cdr" | "ros1", other) => MessageEncoding::Unsupported(format!(
            "schema encoding `{other}` with message encoding `{message_encoding}` (`ros2msg` with `cdr`, `ros1msg` with `ros1` are read)"
        )),
        (other, _) => MessageEncoding::Unsupported(format!("message encoding `{other}` (`cdr` and `ros1` are decoded)")),
    }
}

/// Walk records in `buf` (file offset `base` of `buf[0]`); `in_chunk` forbids nested chunks.
/// Returns the position after a footer record, if one was met.
fn walk(buf: &[u8], base: u64, in_chunk: bool, st: &mut State<'_>) -> Result<Option<usize>, ImportError> {
    let mut pos = 0usize;
    while pos < buf.len() {
        // Inside a chunk, errors give the chunk record's offset (`base`).
        let at = if in_chunk { base } else { base + pos as u64 };
        if buf.len() - pos < 9 {
            return Err(if in_chunk {
                corrupt("MCAP chunk", at, "a record header runs past the end of the chunk")
            } else {
                ImportError::Truncated {
                    what: "an MCAP record header".into(),
                    offset: at,
                    needed: 9,
                    len: base + buf.len() as u64,
                }
            });
        }
        let op = buf[pos];
        let rlen = u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap_or([0; 8]));
        let start = pos + 9;
        if rlen > (buf.len() - start) as u64 {
            return Err(if in_chunk {
                corrupt(
                    "MCAP chunk",
                    at,
                    format!("record (opcode {op:#04x}) of {rlen} bytes runs past the end of the chunk"),
                )
            } else {
                ImportError::Truncated {
                    what: format!("MCAP record (opcode {op:#04x})"),
                    offset: start as u64 + base,
                    needed: rlen,
                    len: base + buf.len() as u64,
                }
            });
        }
        let content = &buf[start..start + rlen as usize];
        let cbase = base + start as u64;
        match op {
            OP_SCHEMA => {
                let cbase = if in_chunk { base } else { cbase };
                let mut f = Fields {
                    b: content,
                    pos: 0,
                    base: cbase,
                    what: "MCAP schema record",
                };
                let id = f.u16()?;
                let name = f.string()?;
                let encoding = f.string()?;
                let data = String::from_utf8_lossy(f.bytes32()?).into_owned();
                st.schemas.entry(id).or_insert(SchemaRec { name, encoding, data });
            }
            OP_CHANNEL => {
                let cbase = if in_chunk { base } else { cbase };
                let mut f = Fields {
                    b: content,
                    pos: 0,
                    base: cbase,
                    what: "MCAP channel record",
                };
                let id = f.u16()? as u32;
                let schema_id = f.u16()?;
                let topic = f.string()?;
                let message_encoding = f.string()?;
                if !st.out.connections.iter().any(|c| c.id == id) {
                    let (type_name, definition, encoding) = match st.schemas.get(&schema_id) {
                        None if schema_id == 0 => (
                            String::new(),
                            String::new(),
                            MessageEncoding::Unsupported(format!("channel `{topic}` has no schema")),
                        ),
                        None => {
                            return Err(corrupt(
                                "MCAP channel record",
                                at,
                                format!(
                                    "channel `{topic}` refers to schema {schema_id}, which is not defined before it"
                                ),
                            ))
                        }
                        Some(s) => {
                            let enc = channel_encoding(&message_encoding, &s.encoding);
                            (s.name.clone(), s.data.clone(), enc)
                        }
                    };
                    st.kept.insert(id, super::bag::keeps(st.filter, &topic));
                    st.out.connections.push(BagConnection {
                        id,
                        topic,
                        type_name,
                        md5sum: String::new(),
                        definition,
                        caller_id: String::new(),
                        encoding,
                    });
                }
            }
            OP_MESSAGE => {
                let cbase = if in_chunk { base } else { cbase };
                let mut f = Fields {
                    b: content,
                    pos: 0,
                    base: cbase,
                    what: "MCAP message record",
                };
                let conn = f.u16()? as u32;
                let _sequence = f.u32()?;
                let log_time = f.u64()?;
                let _publish_time = f.u64()?;
                let keep = st.kept.get(&conn).copied().unwrap_or(true);
                let data = if keep { f.rest().to_vec() } else { Vec::new() };
                st.out.messages.push(BagMessage {
                    conn,
                    time_ns: log_time,
                    chunk_offset: in_chunk.then_some(base),
                    data,
                });
            }
            OP_CHUNK if in_chunk => return Err(corrupt("MCAP chunk", at, "a chunk inside a chunk")),
            OP_CHUNK => {
                let mut f = Fields {
                    b: content,
                    pos: 0,
                    base: cbase,
                    what: "MCAP chunk record",
                };
                let _start = f.u64()?;
                let _end = f.u64()?;
                let size = f.u64()?;
                let crc = f.u32()?;
                let compression = f.string()?;
                let n = f.u64()?;
                if n > (content.len() - f.pos) as u64 {
                    return Err(corrupt(
                        "MCAP chunk record",
                        at,
                        format!("its records ({n} bytes) run past the end of the record"),
                    ));
                }
                let stored = f.take(n as usize)?;
                if size > MAX_CHUNK_BYTES {
                    return Err(corrupt(
                        "MCAP chunk record",
                        at,
                        format!("announces {size} uncompressed bytes (limit {MAX_CHUNK_BYTES})"),
                    ));
                }
                let data = decompress(&compression, stored, size, at)?;
                if crc != 0 && crc32fast::hash(&data) != crc {
                    return Err(corrupt(
                        "MCAP chunk record",
                        at,
                        "the uncompressed records do not match the chunk's CRC",
                    ));
                }
                let kind = if compression.is_empty() {
                    "none".to_string()
                } else {
                    compression.clone()
                };
                if !st.out.compression.contains(&kind) {
                    st.out.compression.push(kind);
                }
                walk(&data, at, true, st)?;
            }
            OP_FOOTER if !in_chunk => return Ok(Some(start + rlen as usize)),
            _ => {} // header, indexes, statistics, attachments, metadata, data end: not needed
        }
        pos = start + rlen as usize;
    }
    Ok(None)
}

fn decompress(compression: &str, stored: &[u8], size: u64, at: u64) -> Result<Vec<u8>, ImportError> {
    let mut out = Vec::new();
    let limit = size + 1;
    let r = match compression {
        "" => {
            out.extend_from_slice(stored);
            Ok(())
        }
        "lz4" => lz4::Decoder::new(stored).and_then(|d| d.take(limit).read_to_end(&mut out).map(|_| ())),
        "zstd" => {
            zstd::stream::read::Decoder::new(stored).and_then(|d| d.take(limit).read_to_end(&mut out).map(|_| ()))
        }
        other => {
            return Err(corrupt(
                "MCAP chunk record",
                at,
                format!("unknown compression `{other}` (none, lz4 or zstd)"),
            ))
        }
    };
    r.map_err(|e| {
        corrupt(
            "MCAP chunk record",
            at,
            format!("{compression} decompression failed: {e}"),
        )
    })?;
    if out.len() as u64 != size {
        return Err(corrupt(
            "MCAP chunk record",
            at,
            format!("decompresses to {} bytes, the chunk announces {size}", out.len()),
        ));
    }
    Ok(out)
}

/// Read an MCAP file's channels and messages (the bytes of the topics `filter` keeps).
pub fn read_mcap(bytes: &[u8], filter: super::bag::TopicFilter<'_>) -> Result<RawBag, ImportError> {
    let magic = super::MCAP_MAGIC;
    if !bytes.starts_with(magic) {
        return Err(ImportError::UnknownFormat {
            detail: "the file does not start with the MCAP magic".into(),
        });
    }
    let mut st = State { schemas: BTreeMap::new(), out: RawBag::default(), filter, kept: BTreeMap::new() };
    let body = &bytes[magic.len()..];
    let end = walk(body, magic.len() as u64, false, &mut st)?;
    let Some(end) = end else {
        return Err(ImportError::Truncated {
            what: "the MCAP file (no footer record)".into(),
            offset: bytes.len() as u64,
            needed: 1,
            len: bytes.len() as u64,
        });
    };
    if &body[end..] != magic {
        return Err(corrupt(
            "MCAP file",
            (magic.len() + end) as u64,
            "the footer record is not followed by exactly the closing magic bytes",
        ));
    }
    if let Some(m) = st
        .out
        .messages
        .iter()
        .find(|m| !st.out.connections.iter().any(|c| c.id == m.conn))
    {
        return Err(corrupt(
            "MCAP message record",
            0,
            format!("refers to channel {}, which is not defined", m.conn),
        ));
    }
    Ok(st.out)
}
