//! Import errors: each names what is wrong (byte offset, topic, field, option).

use thiserror::Error;

use crate::runs::model::RunError;

/// Why a recording could not be imported. Nothing is imported when any of these occurs.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum ImportError {
    /// The bytes are not a recording in a supported format.
    #[error("not a ROS1 bag or MCAP file: {detail}")]
    UnknownFormat { detail: String },
    /// A recognised format that this importer does not read (yet).
    #[error("{format} files are not supported: {detail}")]
    UnsupportedFormat { format: String, detail: String },
    /// The file ends before the structure it announces.
    #[error(
        "the file is truncated: {what} at byte offset {offset} needs {needed} bytes, but the file has {len} bytes"
    )]
    Truncated {
        what: String,
        offset: u64,
        needed: u64,
        len: u64,
    },
    /// The bag has no index (the recorder did not close it): `rosbag reindex` repairs it.
    #[error("the bag is not indexed (index_pos = 0 in the bag header): the recording was not closed cleanly; run `rosbag reindex` on it first")]
    Unindexed,
    /// A record is malformed.
    #[error("corrupt bag: {what} at byte offset {offset}: {detail}")]
    Corrupt { what: String, offset: u64, detail: String },
    /// A topic's type has no usable definition in the file.
    #[error("topic `{topic}` (type `{type_name}`): {detail}")]
    UnknownType {
        topic: String,
        type_name: String,
        detail: String,
    },
    /// A topic's stored definition cannot be parsed.
    #[error("topic `{topic}` (type `{type_name}`): bad message definition: {detail}")]
    Definition {
        topic: String,
        type_name: String,
        detail: String,
    },
    /// A message does not decode with its definition.
    #[error("topic `{topic}`, message {index}{}: {detail}", .chunk_offset.map(|o| format!(" (chunk at byte offset {o})")).unwrap_or_default())]
    Decode {
        topic: String,
        index: usize,
        chunk_offset: Option<u64>,
        detail: String,
    },
    /// A topic the mapping requires is not in the recording.
    #[error("topic `{topic}` for {role} is not in the recording (topics present: {available}); give the role's topic (`{key}=TOPIC`) or, to import without it, mark it optional (`optional={key}`)")]
    MissingTopic {
        role: String,
        /// The role's option key (`dvl`, `current`, ...).
        key: String,
        topic: String,
        available: String,
    },
    /// A topic is present but its messages lack a field the role needs.
    #[error("topic `{topic}` (type `{type_name}`) for {role}: field `{field}` {detail}")]
    MissingField {
        role: String,
        topic: String,
        type_name: String,
        field: String,
        detail: String,
    },
    /// An import option is invalid.
    #[error("option `{field}`: {reason}")]
    InvalidOption { field: String, reason: String },
    /// The assembled run does not validate.
    #[error("the imported run is invalid: {0}")]
    InvalidRun(RunError),
    /// Writing the temporary file for the bag reader failed.
    #[error("I/O error while reading the bag: {0}")]
    Io(String),
}

impl ImportError {
    /// A stable machine-readable code (`import.truncated`, ...), for problem details.
    pub fn code(&self) -> &'static str {
        match self {
            ImportError::UnknownFormat { .. } => "import.unknown_format",
            ImportError::UnsupportedFormat { .. } => "import.unsupported_format",
            ImportError::Truncated { .. } => "import.truncated",
            ImportError::Unindexed => "import.unindexed",
            ImportError::Corrupt { .. } => "import.corrupt",
            ImportError::UnknownType { .. } => "import.unknown_type",
            ImportError::Definition { .. } => "import.bad_definition",
            ImportError::Decode { .. } => "import.decode",
            ImportError::MissingTopic { .. } => "import.missing_topic",
            ImportError::MissingField { .. } => "import.missing_field",
            ImportError::InvalidOption { .. } => "import.invalid_option",
            ImportError::InvalidRun(_) => "import.invalid_run",
            ImportError::Io(_) => "import.io",
        }
    }

    /// The option path (`topics.dvl`) or topic the error is about, when there is one.
    pub fn field(&self) -> Option<String> {
        match self {
            ImportError::InvalidOption { field, .. } => Some(field.clone()),
            ImportError::MissingTopic { topic, .. }
            | ImportError::UnknownType { topic, .. }
            | ImportError::Definition { topic, .. }
            | ImportError::Decode { topic, .. } => Some(topic.clone()),
            ImportError::MissingField { topic, field, .. } => Some(format!("{topic}.{field}")),
            ImportError::InvalidRun(e) => Some(e.field.clone()),
            _ => None,
        }
    }

    /// True when the error is in the request's options rather than in the file.
    pub fn is_option_error(&self) -> bool {
        matches!(self, ImportError::InvalidOption { .. })
    }
}
