//! ROS 2 SQLite bags (`.db3`): opened read-only and immutable, so no `-wal`/`-shm` sidecar files
//! are created (the data folder may be read-only). Definitions come from the
//! `message_definitions` table when the bag has one (rosbag2 Iron and later), from the built-in
//! standard messages otherwise.

use super::{Format, LogReader, ReadEnd, Sink, SourceChannel};
use rusqlite::{Connection, OpenFlags};
use std::collections::HashMap;
use std::path::Path;

pub struct Db3Reader;

fn open(path: &Path) -> rusqlite::Result<Connection> {
    let uri = format!(
        "file:{}?immutable=1",
        path.display()
            .to_string()
            .replace('?', "%3f")
            .replace('#', "%23")
    );
    Connection::open_with_flags(
        uri,
        OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
}

impl LogReader for Db3Reader {
    fn format(&self) -> Format {
        Format::Db3
    }

    fn read(&self, path: &Path, _total: u64, sink: &mut dyn Sink) -> ReadEnd {
        let conn = match open(path) {
            Ok(c) => c,
            Err(e) => return ReadEnd::fatal(0, &format!("cannot open as SQLite: {e}")),
        };
        let mut defs: HashMap<String, (String, Vec<u8>)> = HashMap::new();
        if let Ok(mut stmt) = conn.prepare(
            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions",
        ) {
            if let Ok(rows) = stmt.query_map([], |r| {
                Ok((
                    r.get::<_, String>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                ))
            }) {
                for (ty, enc, text) in rows.flatten() {
                    if !text.is_empty() {
                        defs.insert(ty, (enc, text.into_bytes()));
                    }
                }
            }
        }
        let topics: Vec<(i64, String, String, String)> = match conn
            .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
            .and_then(|mut s| {
                s.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))?
                    .collect()
            }) {
            Ok(t) => t,
            Err(e) => {
                return ReadEnd::fatal(0, &format!("not a rosbag2 database (topics table): {e}"));
            }
        };
        for (id, name, ty, ser) in &topics {
            let (enc, schema) = match defs.get(ty) {
                Some((enc, text)) => (enc.clone(), text.clone()),
                None => (
                    "ros2msg".into(),
                    crate::ros::builtin::ros2msg_schema(ty)
                        .unwrap_or_default()
                        .into_bytes(),
                ),
            };
            sink.channel(
                *id as u32,
                SourceChannel {
                    topic: name.clone(),
                    ty: ty.clone(),
                    message_encoding: ser.clone(),
                    schema_encoding: enc,
                    schema,
                    source_id: *id as u32,
                },
            );
        }
        let mut end = ReadEnd::default();
        let mut stmt = match conn
            .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
        {
            Ok(s) => s,
            Err(e) => {
                return ReadEnd::fatal(0, &format!("not a rosbag2 database (messages table): {e}"));
            }
        };
        let mut rows = match stmt.query([]) {
            Ok(r) => r,
            Err(e) => return end.cut(0, 0, &e.to_string()),
        };
        let mut seq: HashMap<i64, u32> = HashMap::new();
        loop {
            match rows.next() {
                Ok(Some(r)) => {
                    let (Ok(tid), Ok(ts)) = (r.get::<_, i64>(0), r.get::<_, i64>(1)) else {
                        end.skip(0, "message row with bad topic id or timestamp".into());
                        continue;
                    };
                    let data: Vec<u8> = r.get(2).unwrap_or_default();
                    let s = seq.entry(tid).or_insert(0);
                    *s += 1;
                    sink.message(tid as u32, *s, ts, ts, &data);
                }
                Ok(None) => return end,
                Err(e) => return end.cut(0, 0, &format!("reading messages: {e}")),
            }
        }
    }
}
