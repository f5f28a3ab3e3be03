//! ROS 2 bags in sqlite3 storage (`.db3`, rosbag2's default storage before Iron), read through
//! SQLite with the store's own library (sqlx).
//!
//! rosbag2's schema: `topics(id, name, type, serialization_format, …)`,
//! `messages(id, topic_id, timestamp, data)` and, from schema version 4 (Iron and later, and
//! what `rosbags` writes as version 9), `message_definitions(topic_type, encoding,
//! encoded_message_definition, …)`: the same `ros2msg` text an MCAP schema carries. The
//! importer decodes messages from the definitions stored in the file only (no layout is
//! hard-coded), so a `.db3` without that table (recorded with Humble or earlier) is refused
//! with what to do.
//!
//! SQLite opens files, not byte buffers: the bytes are written to a private temporary file and
//! opened read-only.

use std::collections::BTreeMap;
use std::io::Write;

use sqlx::sqlite::{SqliteConnectOptions, SqliteConnection};
use sqlx::{ConnectOptions, Connection, Row};

use super::ImportError;
use super::bag::{BagConnection, BagMessage, MessageEncoding, RawBag};

fn unsupported(format: &str, detail: impl Into<String>) -> ImportError {
    ImportError::UnsupportedFormat { format: format.into(), detail: detail.into() }
}

fn damaged(detail: String) -> ImportError {
    ImportError::Corrupt { what: "ROS 2 sqlite3 storage (.db3)".into(), offset: 0, detail }
}

/// Read a rosbag2 sqlite3 storage file: its topics as connections, its messages by timestamp
/// (the bytes of the topics `filter` keeps).
pub fn read_db3(bytes: &[u8], filter: super::bag::TopicFilter<'_>) -> Result<RawBag, ImportError> {
    let mut file = tempfile::Builder::new().prefix("sdpgd-import-").suffix(".db3").tempfile().map_err(|e| ImportError::Io(format!("a temporary file for the .db3: {e}")))?;
    file.write_all(bytes).and_then(|_| file.flush()).map_err(|e| ImportError::Io(format!("writing the .db3 to a temporary file: {e}")))?;
    let path = file.path().to_path_buf();
    let read = async move {
        let mut conn = SqliteConnectOptions::new().filename(&path).read_only(true).immutable(true).connect().await.map_err(|e| damaged(format!("SQLite cannot open it: {e}")))?;
        let out = read_tables(&mut conn, filter).await;
        let _ = conn.close().await;
        out
    };
    // On a blocking thread of the server's runtime, use that runtime; from the CLI, a small one.
    match tokio::runtime::Handle::try_current() {
        Ok(h) => h.block_on(read),
        Err(_) => tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| ImportError::Io(e.to_string()))?.block_on(read),
    }
}

async fn read_tables(conn: &mut SqliteConnection, filter: super::bag::TopicFilter<'_>) -> Result<RawBag, ImportError> {
    let tables: Vec<String> = sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'table'")
        .fetch_all(&mut *conn)
        .await
        .map_err(|e| damaged(format!("its tables cannot be listed: {e}")))?;
    for t in ["topics", "messages"] {
        if !tables.iter().any(|n| n == t) {
            return Err(unsupported("SQLite database", format!("this one has no `{t}` table, so it is not a ROS 2 sqlite3 storage file (.db3)")));
        }
    }
    if !tables.iter().any(|n| n == "message_definitions") {
        return Err(unsupported(
            "pre-Iron ROS 2 sqlite3 storage (.db3)",
            "this bag stores no message definitions (rosbag2 writes them from Iron on; this one was recorded with an older \
             distribution), and the importer decodes only from the definitions in the file: convert it to MCAP on the machine \
             that recorded it (`ros2 bag convert -i BAG_DIR -o out.yaml` with `storage_id: mcap`), which embeds the definitions, \
             and import the .mcap",
        ));
    }
    let definitions: BTreeMap<String, (String, String)> = sqlx::query("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
        .fetch_all(&mut *conn)
        .await
        .map_err(|e| damaged(format!("table `message_definitions`: {e}")))?
        .into_iter()
        .map(|r| (r.get::<String, _>(0), (r.get::<String, _>(1), r.get::<String, _>(2))))
        .collect();
    let topics = sqlx::query("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
        .fetch_all(&mut *conn)
        .await
        .map_err(|e| damaged(format!("table `topics`: {e}")))?;
    let mut connections = Vec::new();
    for r in topics {
        let id: i64 = r.get(0);
        let (topic, type_name, serialization): (String, String, String) = (r.get(1), r.get(2), r.get(3));
        let id = u32::try_from(id).map_err(|_| damaged(format!("topic `{topic}` has id {id}")))?;
        let (encoding, definition) = match definitions.get(&type_name) {
            Some((enc, def)) if serialization == "cdr" && enc == "ros2msg" => (MessageEncoding::Cdr, def.clone()),
            Some((enc, _)) => (
                MessageEncoding::Unsupported(format!("serialization `{serialization}` with a `{enc}` definition (`cdr` with `ros2msg` is decoded)")),
                String::new(),
            ),
            None => (MessageEncoding::Unsupported(format!("no message definition of `{type_name}` in the bag")), String::new()),
        };
        connections.push(BagConnection { id, topic, type_name, md5sum: String::new(), definition, caller_id: String::new(), encoding });
    }
    // Only the kept topics' bytes leave SQLite (ids are integers from the file, not input text).
    let kept: Vec<String> = connections.iter().filter(|c| super::bag::keeps(filter, &c.topic)).map(|c| c.id.to_string()).collect();
    let select = format!("SELECT topic_id, timestamp, CASE WHEN topic_id IN ({}) THEN data ELSE X'' END FROM messages ORDER BY timestamp, id", kept.join(","));
    let rows = sqlx::query(sqlx::AssertSqlSafe(select))
        .fetch_all(&mut *conn)
        .await
        .map_err(|e| damaged(format!("table `messages`: {e}")))?;
    let mut messages = Vec::with_capacity(rows.len());
    for r in rows {
        let (topic_id, timestamp): (i64, i64) = (r.get(0), r.get(1));
        let conn = u32::try_from(topic_id).ok().filter(|id| connections.iter().any(|c| c.id == *id));
        let Some(conn) = conn else {
            return Err(damaged(format!("a message refers to topic id {topic_id}, which is not in `topics`")));
        };
        let time_ns = u64::try_from(timestamp).map_err(|_| damaged(format!("a message has the negative timestamp {timestamp}")))?;
        messages.push(BagMessage { conn, time_ns, chunk_offset: None, data: r.get::<Vec<u8>, _>(2) });
    }
    Ok(RawBag { connections, messages, compression: vec!["none".into()] })
}
