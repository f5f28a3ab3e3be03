//! ROS1 message definitions (the `.msg` IDL) as stored in a bag's connection records.
//!
//! A connection's `message_definition` holds the main type's text followed by every type it
//! depends on, each introduced by a line of `=` characters and a line `MSG: pkg/Type`. This module
//! parses that text ([`parse_definition`]), resolves nested type names the way `genmsg` does
//! (`Header` → `std_msgs/Header`; a short name → the enclosing package first, then any unique
//! match), rejects recursive types, and computes the ROS1 md5sum of each type from its definition
//! ([`Schema::md5sum`]) so it can be checked against the connection's `md5sum`.
//!
//! Nothing here knows any concrete message layout: everything comes from the text.

use std::collections::HashMap;

/// Largest fixed array length accepted in a definition (guards size computations).
const MAX_FIXED_ARRAY: usize = 1 << 24;

/// Which IDL a definition is written in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Dialect {
    /// ROS1 `.msg` (bag connection records).
    #[default]
    Ros1,
    /// ROS2 `.msg` (MCAP `ros2msg` schemas): `pkg/msg/Type` names, bounded strings and arrays
    /// (`string<=8`, `T[<=4]`), default values after the field name.
    Ros2,
}

/// `pkg/msg/Type` → `pkg/Type` (ROS2 names; ROS1 names are unchanged).
pub fn normalize_type_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    if parts.len() == 3 && parts[1] == "msg" {
        format!("{}/{}", parts[0], parts[2])
    } else {
        name.to_string()
    }
}

/// ROS1 builtin field types.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Primitive {
    Bool,
    Int8,
    UInt8,
    Int16,
    UInt16,
    Int32,
    UInt32,
    Int64,
    UInt64,
    Float32,
    Float64,
    String,
    Time,
    Duration,
}

impl Primitive {
    /// The builtin named `name` (`char` and `byte` are the deprecated aliases of uint8 / int8).
    pub fn from_name(name: &str) -> Option<Primitive> {
        Some(match name {
            "bool" => Primitive::Bool,
            "int8" | "byte" => Primitive::Int8,
            "uint8" | "char" => Primitive::UInt8,
            "int16" => Primitive::Int16,
            "uint16" => Primitive::UInt16,
            "int32" => Primitive::Int32,
            "uint32" => Primitive::UInt32,
            "int64" => Primitive::Int64,
            "uint64" => Primitive::UInt64,
            "float32" => Primitive::Float32,
            "float64" => Primitive::Float64,
            "string" => Primitive::String,
            "time" => Primitive::Time,
            "duration" => Primitive::Duration,
            _ => return None,
        })
    }

    /// Bytes on the wire (strings: the 4-byte length prefix only).
    pub fn min_wire_size(self) -> usize {
        match self {
            Primitive::Bool | Primitive::Int8 | Primitive::UInt8 => 1,
            Primitive::Int16 | Primitive::UInt16 => 2,
            Primitive::Int32 | Primitive::UInt32 | Primitive::Float32 | Primitive::String => 4,
            Primitive::Int64 | Primitive::UInt64 | Primitive::Float64 | Primitive::Time | Primitive::Duration => 8,
        }
    }
}

/// Array shape of a field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArrayKind {
    /// A single value.
    Scalar,
    /// `T[n]`: exactly n values, no length prefix.
    Fixed(usize),
    /// `T[]`: a u32 count, then the values.
    Variable,
}

/// A field's type as written, before nested names are resolved.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TypeRef {
    Primitive(Primitive),
    /// A message type name as written (`Vector3`, `geometry_msgs/Vector3`, `Header`).
    Named(String),
}

/// One field line of a definition.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldDef {
    pub name: String,
    /// The type token as written, without the array suffix (used for the md5 text).
    pub type_text: String,
    /// The array suffix as written (`""`, `"[]"`, `"[9]"`).
    pub array_text: String,
    pub ty: TypeRef,
    pub array: ArrayKind,
}

/// One constant line (`uint8 ULTRASOUND=0`): skipped by the decoder, kept for the md5sum.
#[derive(Clone, Debug, PartialEq)]
pub struct ConstantDef {
    pub type_text: String,
    pub name: String,
    pub value_text: String,
}

/// One message type's definition.
#[derive(Clone, Debug, PartialEq)]
pub struct MsgDef {
    /// Full name `pkg/Type`.
    pub name: String,
    pub fields: Vec<FieldDef>,
    pub constants: Vec<ConstantDef>,
}

impl MsgDef {
    /// The package part of the name (`geometry_msgs` for `geometry_msgs/Twist`).
    pub fn package(&self) -> &str {
        self.name.split_once('/').map(|(p, _)| p).unwrap_or("")
    }
}

/// Why a definition cannot be used.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DefinitionError {
    /// The type whose text is wrong or incomplete.
    pub type_name: String,
    /// 1-based line within the connection's `message_definition`, when known.
    pub line: Option<usize>,
    pub reason: String,
    /// True when a referenced type has no definition in the file (an "unknown type").
    pub unknown_type: bool,
}

impl std::fmt::Display for DefinitionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(l) => write!(f, "definition of `{}`, line {l}: {}", self.type_name, self.reason),
            None => write!(f, "definition of `{}`: {}", self.type_name, self.reason),
        }
    }
}

fn is_separator(line: &str) -> bool {
    let t = line.trim();
    t.len() >= 3 && t.bytes().all(|b| b == b'=')
}

fn strip_comment(line: &str) -> &str {
    match line.find('#') {
        Some(i) => &line[..i],
        None => line,
    }
}

fn valid_name(name: &str) -> bool {
    let mut chars = name.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic()) && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

fn valid_type_name(name: &str) -> bool {
    let parts: Vec<&str> = name.split('/').collect();
    parts.len() <= 2 && parts.iter().all(|p| valid_name(p))
}

/// Parse one type's body (lines `first_line..`), named `name`.
fn parse_body(name: &str, lines: &[(usize, &str)], dialect: Dialect) -> Result<MsgDef, DefinitionError> {
    let err = |line: usize, reason: String| DefinitionError {
        type_name: name.to_string(),
        line: Some(line),
        reason,
        unknown_type: false,
    };
    let mut fields = Vec::new();
    let mut constants = Vec::new();
    for &(lineno, raw) in lines {
        let clean = strip_comment(raw).trim();
        if clean.is_empty() {
            continue;
        }
        let (type_tok, rest) = match clean.split_once(char::is_whitespace) {
            Some((t, r)) => (t, r.trim()),
            None => return Err(err(lineno, format!("expected `type name`, found `{clean}`"))),
        };
        // A constant has `=` outside a ROS2 bound (`string<=8`, `T[<=4]`).
        if clean.replace("<=", "").contains('=') {
            // A constant. String constants take the raw rest of the line (comments included).
            let (cname, value) = if type_tok == "string" {
                let raw_rest = raw.trim_start();
                let raw_rest = &raw_rest[type_tok.len()..];
                match raw_rest.split_once('=') {
                    Some((n, v)) => (n.trim().to_string(), v.trim().to_string()),
                    None => return Err(err(lineno, "string constant without `=`".into())),
                }
            } else {
                match rest.split_once('=') {
                    Some((n, v)) => (n.trim().to_string(), v.trim().to_string()),
                    None => return Err(err(lineno, "constant without `=`".into())),
                }
            };
            match Primitive::from_name(type_tok) {
                Some(Primitive::Time | Primitive::Duration) | None => {
                    return Err(err(
                        lineno,
                        format!("constant `{cname}` has type `{type_tok}`, which cannot be a constant"),
                    ))
                }
                Some(_) => {}
            }
            if !valid_name(&cname) {
                return Err(err(lineno, format!("invalid constant name `{cname}`")));
            }
            constants.push(ConstantDef {
                type_text: type_tok.to_string(),
                name: cname,
                value_text: value,
            });
            continue;
        }
        // ROS2 allows a default value after the name (`int32 x 5`); it does not change the wire.
        let words = rest.split_whitespace().count();
        if words != 1 && !(dialect == Dialect::Ros2 && words > 1) {
            return Err(err(lineno, format!("expected `type name`, found `{clean}`")));
        }
        let fname = rest.split_whitespace().next().unwrap_or("");
        let owned_tok;
        let type_tok = if dialect == Dialect::Ros2 {
            // Bounded strings `string<=N` are strings; bounded arrays `T[<=N]` are sequences.
            let (base, arr) = match type_tok.find('[') {
                Some(i) => (&type_tok[..i], &type_tok[i..]),
                None => (type_tok, ""),
            };
            let base = match base.find("<=") {
                Some(i) if base.starts_with("string") || base.starts_with("wstring") => &base[..i],
                _ => base,
            };
            if base == "wstring" {
                return Err(err(
                    lineno,
                    format!("field `{fname}`: wstring (UTF-16) fields are not supported"),
                ));
            }
            let arr = if arr.starts_with("[<=") { "[]" } else { arr };
            owned_tok = format!("{}{arr}", normalize_type_name(base));
            owned_tok.as_str()
        } else {
            type_tok
        };
        if !valid_name(fname) {
            return Err(err(lineno, format!("invalid field name `{fname}`")));
        }
        let (base, array_text, array) = match type_tok.find('[') {
            None => (type_tok, "", ArrayKind::Scalar),
            Some(i) => {
                let suffix = &type_tok[i..];
                if !suffix.ends_with(']') || suffix.len() < 2 {
                    return Err(err(lineno, format!("malformed array type `{type_tok}`")));
                }
                let inner = &suffix[1..suffix.len() - 1];
                let kind = if inner.is_empty() {
                    ArrayKind::Variable
                } else {
                    match inner.parse::<usize>() {
                        Ok(n) if n <= MAX_FIXED_ARRAY => ArrayKind::Fixed(n),
                        Ok(n) => {
                            return Err(err(
                                lineno,
                                format!("fixed array length {n} is too large (limit {MAX_FIXED_ARRAY})"),
                            ))
                        }
                        Err(_) => return Err(err(lineno, format!("malformed array length in `{type_tok}`"))),
                    }
                };
                (&type_tok[..i], suffix, kind)
            }
        };
        let ty = match Primitive::from_name(base) {
            Some(p) => TypeRef::Primitive(p),
            None if valid_type_name(base) => TypeRef::Named(base.to_string()),
            None => return Err(err(lineno, format!("invalid type name `{base}`"))),
        };
        fields.push(FieldDef {
            name: fname.to_string(),
            type_text: base.to_string(),
            array_text: array_text.to_string(),
            ty,
            array,
        });
    }
    Ok(MsgDef {
        name: name.to_string(),
        fields,
        constants,
    })
}

/// Parse a connection's `message_definition` for the main type `main_type` (`pkg/Type`): the
/// main definition first, then every `MSG: pkg/Type` block.
pub fn parse_definition(main_type: &str, text: &str) -> Result<Vec<MsgDef>, DefinitionError> {
    parse_definition_in(main_type, text, Dialect::Ros1)
}

/// [`parse_definition`] for a given IDL dialect.
pub fn parse_definition_in(main_type: &str, text: &str, dialect: Dialect) -> Result<Vec<MsgDef>, DefinitionError> {
    let main_owned = if dialect == Dialect::Ros2 {
        normalize_type_name(main_type)
    } else {
        main_type.to_string()
    };
    let main_type = main_owned.as_str();
    if !main_type.contains('/') || !valid_type_name(main_type) {
        return Err(DefinitionError {
            type_name: main_type.to_string(),
            line: None,
            reason: "the connection's type must be `package/Type`".into(),
            unknown_type: false,
        });
    }
    let lines: Vec<(usize, &str)> = text.lines().enumerate().map(|(i, l)| (i + 1, l)).collect();
    let mut blocks: Vec<(String, Vec<(usize, &str)>)> = vec![(main_type.to_string(), Vec::new())];
    let mut expect_header = false;
    for (lineno, line) in lines {
        if is_separator(line) {
            expect_header = true;
            continue;
        }
        if expect_header {
            if line.trim().is_empty() {
                continue;
            }
            let header = line.trim();
            let Some(name) = header.strip_prefix("MSG:") else {
                return Err(DefinitionError {
                    type_name: main_type.to_string(),
                    line: Some(lineno),
                    reason: format!("expected `MSG: package/Type` after a separator line, found `{header}`"),
                    unknown_type: false,
                });
            };
            let name_owned = if dialect == Dialect::Ros2 {
                normalize_type_name(name.trim())
            } else {
                name.trim().to_string()
            };
            let name = name_owned.as_str();
            if !name.contains('/') || !valid_type_name(name) {
                return Err(DefinitionError {
                    type_name: main_type.to_string(),
                    line: Some(lineno),
                    reason: format!("invalid dependent type name `{name}`"),
                    unknown_type: false,
                });
            }
            blocks.push((name.to_string(), Vec::new()));
            expect_header = false;
            continue;
        }
        if let Some(b) = blocks.last_mut() {
            b.1.push((lineno, line));
        }
    }
    let mut defs = Vec::with_capacity(blocks.len());
    for (name, body) in &blocks {
        defs.push(parse_body(name, body, dialect)?);
    }
    Ok(defs)
}

/// A resolved field type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FieldKind {
    Primitive(Primitive),
    /// Index into [`Schema::types`].
    Message(usize),
}

/// A field ready for decoding.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedField {
    pub name: String,
    pub kind: FieldKind,
    pub array: ArrayKind,
}

/// A type ready for decoding.
#[derive(Clone, Debug, PartialEq)]
pub struct ResolvedType {
    pub name: String,
    pub fields: Vec<ResolvedField>,
    /// Field names, shared by every decoded message of this type.
    pub field_names: std::sync::Arc<[String]>,
    /// Smallest possible encoded size in bytes (saturating).
    pub min_wire_size: usize,
}

/// All types of one connection's definition, resolved, with the main type at index `root`.
#[derive(Clone, Debug, PartialEq)]
pub struct Schema {
    pub types: Vec<ResolvedType>,
    pub root: usize,
    defs: Vec<MsgDef>,
}

impl Schema {
    /// Parse and resolve a connection's definition of `main_type`.
    pub fn from_definition(main_type: &str, text: &str) -> Result<Schema, DefinitionError> {
        let defs = parse_definition(main_type, text)?;
        Schema::resolve(defs)
    }

    /// Parse and resolve a definition in the given dialect.
    pub fn from_definition_in(main_type: &str, text: &str, dialect: Dialect) -> Result<Schema, DefinitionError> {
        let defs = parse_definition_in(main_type, text, dialect)?;
        Schema::resolve(defs)
    }

    /// Resolve nested names, check for undefined and recursive types.
    pub fn resolve(defs: Vec<MsgDef>) -> Result<Schema, DefinitionError> {
        let mut index: HashMap<&str, usize> = HashMap::new();
        for (i, d) in defs.iter().enumerate() {
            // A repeated block keeps its first definition (rosbag writers never repeat one).
            index.entry(d.name.as_str()).or_insert(i);
        }
        let short_index = |short: &str| -> Vec<usize> {
            defs.iter()
                .enumerate()
                .filter(|(_, d)| d.name.rsplit('/').next() == Some(short))
                .map(|(i, _)| i)
                .collect()
        };
        let mut types = Vec::with_capacity(defs.len());
        for d in &defs {
            let mut fields = Vec::with_capacity(d.fields.len());
            for f in &d.fields {
                let kind = match &f.ty {
                    TypeRef::Primitive(p) => FieldKind::Primitive(*p),
                    TypeRef::Named(n) => {
                        let resolved = if n.contains('/') {
                            index.get(n.as_str()).copied()
                        } else if n == "Header" {
                            index.get("std_msgs/Header").copied()
                        } else {
                            let local = format!("{}/{}", d.package(), n);
                            index.get(local.as_str()).copied().or_else(|| {
                                let m = short_index(n);
                                (m.len() == 1).then(|| m[0])
                            })
                        };
                        match resolved {
                            Some(i) => FieldKind::Message(i),
                            None => {
                                return Err(DefinitionError {
                                    type_name: d.name.clone(),
                                    line: None,
                                    reason: format!(
                                    "field `{}` has type `{n}`, which is not defined in the file (no `MSG: {}` block)",
                                    f.name,
                                    if n.contains('/') {
                                        n.clone()
                                    } else if n == "Header" {
                                        "std_msgs/Header".into()
                                    } else {
                                        format!("{}/{n}", d.package())
                                    }
                                ),
                                    unknown_type: true,
                                })
                            }
                        }
                    }
                };
                fields.push(ResolvedField {
                    name: f.name.clone(),
                    kind,
                    array: f.array,
                });
            }
            let field_names: std::sync::Arc<[String]> =
                fields.iter().map(|f| f.name.clone()).collect::<Vec<_>>().into();
            types.push(ResolvedType {
                name: d.name.clone(),
                fields,
                field_names,
                min_wire_size: 0,
            });
        }
        // Recursion check (DFS with colours) and minimal sizes in post-order.
        let n = types.len();
        let mut state = vec![0u8; n]; // 0 new, 1 on stack, 2 done
        fn visit(i: usize, types: &mut [ResolvedType], state: &mut [u8]) -> Result<usize, DefinitionError> {
            if state[i] == 2 {
                return Ok(types[i].min_wire_size);
            }
            if state[i] == 1 {
                return Err(DefinitionError {
                    type_name: types[i].name.clone(),
                    line: None,
                    reason: "the type contains itself (recursive message types are not allowed in ROS1)".into(),
                    unknown_type: false,
                });
            }
            state[i] = 1;
            let mut size = 0usize;
            for k in 0..types[i].fields.len() {
                let (kind, array) = (types[i].fields[k].kind, types[i].fields[k].array);
                let elem = match kind {
                    FieldKind::Primitive(p) => p.min_wire_size(),
                    FieldKind::Message(j) => visit(j, types, state)?,
                };
                let s = match array {
                    ArrayKind::Scalar => elem,
                    ArrayKind::Fixed(m) => elem.saturating_mul(m),
                    ArrayKind::Variable => 4,
                };
                size = size.saturating_add(s);
            }
            types[i].min_wire_size = size;
            state[i] = 2;
            Ok(size)
        }
        for i in 0..n {
            visit(i, &mut types, &mut state)?;
        }
        Ok(Schema { types, root: 0, defs })
    }

    /// The main type.
    pub fn root_type(&self) -> &ResolvedType {
        &self.types[self.root]
    }

    /// The ROS1 md5sum of type `i`, computed from its definition as `genmsg` does: constants
    /// `type NAME=value`, then fields `type name` for builtins (array suffix kept) and
    /// `<md5 of the nested type> name` for message fields (array suffix dropped).
    pub fn md5sum(&self, i: usize) -> String {
        let mut memo: HashMap<usize, String> = HashMap::new();
        self.md5_memo(i, &mut memo)
    }

    fn md5_memo(&self, i: usize, memo: &mut HashMap<usize, String>) -> String {
        use md5::{Digest, Md5};
        if let Some(s) = memo.get(&i) {
            return s.clone();
        }
        let d = &self.defs[i];
        let mut text = String::new();
        for c in &d.constants {
            text.push_str(&format!("{} {}={}\n", c.type_text, c.name, c.value_text));
        }
        for (f, r) in d.fields.iter().zip(&self.types[i].fields) {
            match r.kind {
                FieldKind::Primitive(_) => text.push_str(&format!("{}{} {}\n", f.type_text, f.array_text, f.name)),
                FieldKind::Message(j) => {
                    let sub = self.md5_memo(j, memo);
                    text.push_str(&format!("{sub} {}\n", f.name));
                }
            }
        }
        let text = text.trim_end_matches('\n');
        let digest = Md5::digest(text.as_bytes());
        let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        memo.insert(i, hex.clone());
        hex
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VECTOR3: &str = "# comment\n\nfloat64 x\nfloat64 y\nfloat64 z\n";

    fn twist_stamped() -> String {
        format!(
            "Header header\nTwist twist\n\n{sep}\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n\n{sep}\nMSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n\n{sep}\nMSG: geometry_msgs/Vector3\n{VECTOR3}",
            sep = "=".repeat(80)
        )
    }

    #[test]
    fn parses_blocks_and_resolves_header_and_short_names() {
        let s = Schema::from_definition("geometry_msgs/TwistStamped", &twist_stamped()).unwrap();
        assert_eq!(s.types.len(), 4);
        let root = s.root_type();
        assert_eq!(root.name, "geometry_msgs/TwistStamped");
        assert_eq!(root.fields[0].kind, FieldKind::Message(1));
        assert_eq!(s.types[1].name, "std_msgs/Header");
        assert_eq!(root.fields[1].kind, FieldKind::Message(2));
        assert_eq!(s.types[2].fields[0].kind, FieldKind::Message(3));
        // seq 4 + stamp 8 + frame_id 4 ; twist 6 x 8
        assert_eq!(root.min_wire_size, 16 + 48);
    }

    #[test]
    fn known_md5sums_of_standard_types() {
        // Published md5sums of the standard ROS1 messages.
        let v = Schema::from_definition("geometry_msgs/Vector3", VECTOR3).unwrap();
        assert_eq!(v.md5sum(0), "4a842b65f413084dc2b10fb484ea7f17");
        let s = Schema::from_definition("geometry_msgs/TwistStamped", &twist_stamped()).unwrap();
        assert_eq!(s.md5sum(1), "2176decaecbce78abc3b96ef049fabed"); // std_msgs/Header
        assert_eq!(s.md5sum(2), "9f195f881246fdfa2798d1d3eebca84a"); // geometry_msgs/Twist
        assert_eq!(s.md5sum(0), "98d34b0043a2093cf9d9345ab6eef12e"); // geometry_msgs/TwistStamped
                                                                     // Constants count; comments on numeric constants do not.
        let range = "Header header\nuint8 ULTRASOUND=0 # c\nuint8 INFRARED=1\nuint8 radiation_type\nfloat32 field_of_view\nfloat32 min_range\nfloat32 max_range\nfloat32 range\n==========\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";
        let r = Schema::from_definition("sensor_msgs/Range", range).unwrap();
        assert_eq!(r.md5sum(0), "c005c34273dc426c67a020a87bc24148");
        assert_eq!(r.root_type().fields.len(), 6);
    }

    #[test]
    fn arrays_and_aliases() {
        let s =
            Schema::from_definition("p/A", "float64[9] c\nuint8[] data\nchar c2\nbyte b\nstring[3] names\n").unwrap();
        let f = &s.root_type().fields;
        assert_eq!(f[0].array, ArrayKind::Fixed(9));
        assert_eq!(f[1].array, ArrayKind::Variable);
        assert_eq!(f[2].kind, FieldKind::Primitive(Primitive::UInt8));
        assert_eq!(f[3].kind, FieldKind::Primitive(Primitive::Int8));
        assert_eq!(s.root_type().min_wire_size, 72 + 4 + 1 + 1 + 12);
    }

    #[test]
    fn unknown_and_recursive_types_are_errors() {
        let e = Schema::from_definition("p/A", "Header header\nfloat64 x\n").unwrap_err();
        assert!(e.unknown_type && e.reason.contains("std_msgs/Header"), "{e}");
        let e = Schema::from_definition("p/A", "B b\n=====\nMSG: p/B\nA a\n").unwrap_err();
        assert!(!e.unknown_type && e.reason.contains("itself"), "{e}");
        let e = Schema::from_definition("p/A", "float64\n").unwrap_err();
        assert_eq!(e.line, Some(1));
        let e = Schema::from_definition("p/A", "float64[x] a\n").unwrap_err();
        assert!(e.reason.contains("array"), "{e}");
        let e = Schema::from_definition("p/A", "float64 a\n=====\nnot a header\n").unwrap_err();
        assert_eq!(e.line, Some(3));
        assert!(Schema::from_definition("NoPackage", "float64 a\n").is_err());
    }

    #[test]
    fn ros2_dialect_names_bounds_and_defaults() {
        let text = "std_msgs/Header header\nstring<=8 name\nint32[<=4] small\nfloat64[3] v\nint32 count 7\nuint8 MODE=2\n=====\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n=====\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
        let s = Schema::from_definition_in("p/msg/Thing", text, Dialect::Ros2).unwrap();
        let r = s.root_type();
        assert_eq!(r.name, "p/Thing");
        assert_eq!(r.fields.len(), 5);
        assert_eq!(r.fields[1].kind, FieldKind::Primitive(Primitive::String));
        assert_eq!(r.fields[2].array, ArrayKind::Variable);
        assert_eq!(r.fields[3].array, ArrayKind::Fixed(3));
        assert_eq!(r.fields[4].name, "count");
        assert!(
            Schema::from_definition("p/Thing", text).is_err(),
            "ROS1 rejects ROS2 syntax"
        );
        assert!(Schema::from_definition_in("p/msg/W", "wstring w\n", Dialect::Ros2)
            .unwrap_err()
            .reason
            .contains("wstring"));
    }

    #[test]
    fn short_name_resolution_prefers_own_package() {
        let text = "Pose pose\n=====\nMSG: a/Pose\nfloat64 x\n=====\nMSG: b/Pose\nfloat32 y\n";
        let s = Schema::from_definition("a/Top", text).unwrap();
        assert_eq!(s.root_type().fields[0].kind, FieldKind::Message(1));
        let s = Schema::from_definition("c/Top", text);
        assert!(
            s.unwrap_err().unknown_type,
            "ambiguous short names in another package are not guessed"
        );
    }
}
