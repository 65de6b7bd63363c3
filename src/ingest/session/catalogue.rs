//! The [`Catalogue`] of a log: its topics (merged by name), message counts and time span, as
//! `sogm inspect` prints them and the `topics` table stores them.

use crate::ingest::tables::TopicRow;
use crate::ingest::{MessageEntry, Sink, SourceChannel};
use crate::ros::msgdef::normalize_type_name;
use std::collections::{BTreeMap, HashMap};

/// Topic statistics, merged by topic name (a bag may have several connections per topic).
pub struct Catalogue {
    channels: HashMap<u32, SourceChannel>,
    rows: BTreeMap<String, TopicRow>,
    pub messages: i64,
    pub start: Option<i64>,
    pub end: Option<i64>,
    pub profile: String,
    pub list: Vec<MessageEntry>,
    keep_list: bool,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Catalogue {
    pub fn new(keep_list: bool) -> Catalogue {
        Catalogue {
            channels: HashMap::new(),
            rows: BTreeMap::new(),
            messages: 0,
            start: None,
            end: None,
            profile: String::new(),
            list: Vec::new(),
            keep_list,
            metadata: BTreeMap::new(),
        }
    }

    pub fn rows(&self) -> Vec<TopicRow> {
        self.rows.values().cloned().collect()
    }

    pub(super) fn set_decoded(&mut self, topic: &str) {
        if let Some(r) = self.rows.get_mut(topic) {
            r.decoded = true;
        }
    }
}

impl Sink for Catalogue {
    fn channel(&mut self, id: u32, c: SourceChannel) {
        self.rows
            .entry(c.topic.clone())
            .or_insert_with(|| TopicRow {
                topic: c.topic.clone(),
                ty: normalize_type_name(&c.ty),
                message_encoding: c.message_encoding.clone(),
                schema_encoding: c.schema_encoding.clone(),
                schema_hash: blake3::hash(&c.schema).to_hex()[..16].to_string(),
                ..TopicRow::default()
            });
        self.channels.insert(id, c);
    }

    fn message(&mut self, id: u32, sequence: u32, log_time: i64, publish_time: i64, data: &[u8]) {
        let Some(c) = self.channels.get(&id) else {
            return;
        };
        self.messages += 1;
        self.start = Some(self.start.map_or(log_time, |s| s.min(log_time)));
        self.end = Some(self.end.map_or(log_time, |s| s.max(log_time)));
        if let Some(r) = self.rows.get_mut(&c.topic) {
            r.count += 1;
            r.first_ns = Some(r.first_ns.map_or(log_time, |s| s.min(log_time)));
            r.last_ns = Some(r.last_ns.map_or(log_time, |s| s.max(log_time)));
        }
        if self.keep_list {
            self.list.push(MessageEntry {
                topic: c.topic.clone(),
                channel_id: c.source_id,
                sequence,
                log_time,
                publish_time,
                data_len: data.len(),
            });
        }
    }

    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
        self.metadata.insert(name.to_string(), map.clone());
    }

    fn profile(&mut self, profile: &str) {
        self.profile = profile.to_string();
    }
}
