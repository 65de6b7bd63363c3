//! Turns one log into one warehouse session: the [`Catalogue`] of topics, the decoders of the known
//! message types, the staging of Parquet files while reading, and the ordered commits.

use super::pointcloud::{self, Cloud};
use super::tables::{self, TopicRow};
use super::{Format, IngestError, IngestOptions, InputReport, MessageEntry, Sink, SourceChannel};
use crate::ros::decode::{self, View, Wire};
use crate::ros::msgdef::{Schema, normalize_type_name};
use crate::warehouse::{Staged, Table, Warehouse};
use arrow::array::RecordBatch;
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::Path;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender};

/// Frames per staged lidar_points file, and per row group within it.
const FRAMES_PER_FILE: usize = 100;
const FRAMES_PER_GROUP: usize = 10;
const GROUPS_PER_FILE: usize = FRAMES_PER_FILE / FRAMES_PER_GROUP;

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

    fn set_decoded(&mut self, topic: &str) {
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

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kind {
    Cloud,
    Scan,
    Tf { is_static: bool },
    Odometry,
    Truth,
    Actors,
}

struct Decoder {
    kind: Kind,
    schema: Arc<Schema>,
    wire: Wire,
    topic: String,
}

struct Frame {
    cloud: Cloud,
    log_time: i64,
    truth: Option<(Vec<i8>, Vec<i32>)>,
}

struct LidarStream {
    frames: tables::Frames,
    pending: VecDeque<Frame>,
    ready: Vec<Frame>,
    /// The file being written: its part number and the row groups sent to it.
    file: Option<(usize, usize)>,
    staged: Vec<Staged>,
    points: i64,
    dropped: i64,
}

/// The ingest sink.
pub struct SessionBuilder<'w> {
    wh: &'w Warehouse,
    session: String,
    attempt: String,
    part: usize,
    pub cat: Catalogue,
    decoders: HashMap<u32, Decoder>,
    lidar: BTreeMap<String, LidarStream>,
    truth: HashMap<i64, (Vec<i8>, Vec<i32>)>,
    odom: tables::Odometry,
    tf: tables::Transforms,
    actors: tables::Actors,
    dropped_messages: i64,
    notes: BTreeSet<String>,
    write_error: Option<IngestError>,
    /// Lidar files go to the writer thread (`write_lidar`); `None` once the read is over.
    lidar_writer: Option<SyncSender<WriteJob>>,
}

/// One row group of a lidar_points file for the writer thread: Parquet encoding and
/// compression are half of an ingest's work, so they run on the second core while the reader
/// decodes the next frames.
struct WriteJob {
    topic: String,
    /// The file (part number) the group belongs to.
    part: usize,
    /// Frame index of the group's first frame.
    first: i32,
    frames: Vec<Frame>,
    /// The file's last group: close it.
    last: bool,
}

type Written = Vec<(String, Result<Staged, crate::warehouse::WarehouseError>)>;

/// The writer thread: writes each group into its file as it arrives; what it staged (or the
/// first error) per topic comes back when the reader hangs up. Files left open then (a read
/// that failed) are removed.
fn write_lidar(wh: &Warehouse, session: &str, attempt: &str, jobs: Receiver<WriteJob>) -> Written {
    let mut out = Vec::new();
    let mut open: HashMap<usize, crate::warehouse::StageWriter<'_>> = HashMap::new();
    let mut failed = false;
    for job in jobs {
        // After a failure the files are discarded anyway: keep draining so the reader never
        // blocks on a send.
        if failed {
            continue;
        }
        let r = (|| {
            let w = match open.entry(job.part) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(wh.open_stage(Table::LidarPoints, session, attempt, job.part)?)
                }
            };
            w.write_group(frame_batches(job.frames, job.first))?;
            match job.last {
                true => open.remove(&job.part).map(|w| w.finish()).transpose(),
                false => Ok(None),
            }
        })();
        match r {
            Ok(Some(staged)) => out.push((job.topic, Ok(staged))),
            Ok(None) => {}
            Err(e) => {
                failed = true;
                out.push((job.topic, Err(e)));
            }
        }
    }
    out
}

/// One batch per frame of a row group starting at frame index `first`: the Parquet writer
/// encodes each as it comes, so no frame is copied into a row-group-sized array first.
fn frame_batches(frames: Vec<Frame>, first: i32) -> Vec<RecordBatch> {
    frames
        .into_iter()
        .enumerate()
        .map(|(k, f)| {
            tables::FramePoints {
                frame: first + k as i32,
                cloud: f.cloud,
                truth: f.truth,
            }
            .batch()
        })
        .collect()
}

fn kind_of(ty: &str, topic: &str) -> Option<Kind> {
    Some(match normalize_type_name(ty).as_str() {
        "sensor_msgs/PointCloud2" => Kind::Cloud,
        "sensor_msgs/LaserScan" => Kind::Scan,
        "tf2_msgs/TFMessage" | "tf/tfMessage" => Kind::Tf {
            is_static: topic == "/tf_static" || topic.ends_with("/tf_static"),
        },
        "nav_msgs/Odometry" => Kind::Odometry,
        "sogm_msgs/PointTruth" => Kind::Truth,
        "sogm_msgs/ActorStates" => Kind::Actors,
        _ => return None,
    })
}

impl<'w> SessionBuilder<'w> {
    fn new(
        wh: &'w Warehouse,
        session: &str,
        attempt: String,
        lidar_writer: SyncSender<WriteJob>,
    ) -> Self {
        SessionBuilder {
            wh,
            session: session.to_string(),
            attempt,
            part: 0,
            cat: Catalogue::new(false),
            decoders: HashMap::new(),
            lidar: BTreeMap::new(),
            truth: HashMap::new(),
            odom: tables::Odometry::default(),
            tf: tables::Transforms::default(),
            actors: tables::Actors::default(),
            dropped_messages: 0,
            notes: BTreeSet::new(),
            write_error: None,
            lidar_writer: Some(lidar_writer),
        }
    }

    fn stage(
        &mut self,
        table: Table,
        batches: &mut dyn Iterator<Item = arrow::array::RecordBatch>,
    ) -> Option<Staged> {
        if self.write_error.is_some() {
            return None;
        }
        let part = self.part;
        self.part += 1;
        match self
            .wh
            .stage(table, &self.session, &self.attempt, part, batches)
        {
            Ok(s) => Some(s),
            Err(e) => {
                self.write_error = Some(e.into());
                None
            }
        }
    }

    fn decode_into(
        &mut self,
        kind: Kind,
        topic: &str,
        m: &View,
        log_time: i64,
    ) -> Result<(), String> {
        let e = |e: decode::DecodeError| e.to_string();
        match kind {
            Kind::Cloud | Kind::Scan => {
                let cloud = if matches!(kind, Kind::Scan) {
                    pointcloud::from_laserscan(m)
                } else {
                    pointcloud::decode(m)
                }
                .map_err(|e| e.to_string())?;
                let truth = self
                    .truth
                    .remove(&cloud.stamp_ns)
                    .filter(|t| t.0.len() == cloud.x.len());
                let stream = self
                    .lidar
                    .entry(topic.to_string())
                    .or_insert_with(|| LidarStream {
                        frames: tables::Frames::default(),
                        pending: VecDeque::new(),
                        ready: Vec::new(),
                        file: None,
                        staged: Vec::new(),
                        points: 0,
                        dropped: 0,
                    });
                stream.pending.push_back(Frame {
                    cloud,
                    log_time,
                    truth,
                });
                // Truth of a sweep follows it closely in log order; four sweeps is ample.
                while stream.pending.len() > 4 {
                    if let Some(f) = stream.pending.pop_front() {
                        stream.ready.push(f);
                    }
                }
                if stream.ready.len() >= FRAMES_PER_GROUP {
                    self.flush_lidar(topic, false);
                }
            }
            Kind::Truth => {
                let stamp = m
                    .msg("header")
                    .and_then(|h| h.stamp_ns("stamp"))
                    .map_err(e)?;
                let class: Vec<i8> = m
                    .bytes("class")
                    .map_err(e)?
                    .iter()
                    .map(|b| *b as i8)
                    .collect();
                let object: Vec<i32> = m
                    .ints("object_id")
                    .map_err(e)?
                    .iter()
                    .map(|&x| x as i32)
                    .collect();
                if class.len() != object.len() {
                    return Err(format!(
                        "truth with {} classes and {} object ids",
                        class.len(),
                        object.len()
                    ));
                }
                let mut attached = false;
                for s in self.lidar.values_mut() {
                    if let Some(f) = s
                        .pending
                        .iter_mut()
                        .find(|f| f.cloud.stamp_ns == stamp && f.cloud.x.len() == class.len())
                    {
                        f.truth = Some((class.clone(), object.clone()));
                        attached = true;
                    }
                }
                if !attached {
                    self.truth.insert(stamp, (class, object));
                }
            }
            Kind::Tf { is_static } => {
                for t in m.msgs("transforms").map_err(e)? {
                    let h = t.msg("header").map_err(e)?;
                    let tr = t.msg("transform").map_err(e)?;
                    let (p, q) = (
                        tr.msg("translation").map_err(e)?,
                        tr.msg("rotation").map_err(e)?,
                    );
                    self.tf.stamp_ns.push(h.stamp_ns("stamp").map_err(e)?);
                    self.tf.log_time_ns.push(log_time);
                    self.tf.parent.push(
                        h.str("frame_id")
                            .map_err(e)?
                            .trim_start_matches('/')
                            .to_string(),
                    );
                    self.tf.child.push(
                        t.str("child_frame_id")
                            .map_err(e)?
                            .trim_start_matches('/')
                            .to_string(),
                    );
                    self.tf.is_static.push(is_static);
                    let vals = [
                        p.f64("x"),
                        p.f64("y"),
                        p.f64("z"),
                        q.f64("x"),
                        q.f64("y"),
                        q.f64("z"),
                        q.f64("w"),
                    ];
                    for (col, v) in self.tf.values.iter_mut().zip(vals) {
                        col.push(v.map_err(e)?);
                    }
                }
            }
            Kind::Odometry => {
                let h = m.msg("header").map_err(e)?;
                let pose = m.msg("pose").and_then(|p| p.msg("pose")).map_err(e)?;
                let twist = m.msg("twist").and_then(|p| p.msg("twist")).map_err(e)?;
                let (p, q) = (
                    pose.msg("position").map_err(e)?,
                    pose.msg("orientation").map_err(e)?,
                );
                let (l, a) = (
                    twist.msg("linear").map_err(e)?,
                    twist.msg("angular").map_err(e)?,
                );
                let vals = [
                    p.f64("x"),
                    p.f64("y"),
                    p.f64("z"),
                    q.f64("x"),
                    q.f64("y"),
                    q.f64("z"),
                    q.f64("w"),
                    l.f64("x"),
                    l.f64("y"),
                    l.f64("z"),
                    a.f64("x"),
                    a.f64("y"),
                    a.f64("z"),
                ];
                let vals: Vec<f64> = vals.into_iter().collect::<Result<_, _>>().map_err(e)?;
                self.odom.topic.push(topic.to_string());
                self.odom.stamp_ns.push(h.stamp_ns("stamp").map_err(e)?);
                self.odom.log_time_ns.push(log_time);
                self.odom.frame_id.push(
                    h.str("frame_id")
                        .map_err(e)?
                        .trim_start_matches('/')
                        .to_string(),
                );
                self.odom.child.push(
                    m.str("child_frame_id")
                        .map_err(e)?
                        .trim_start_matches('/')
                        .to_string(),
                );
                for (col, v) in self.odom.values.iter_mut().zip(vals) {
                    col.push(v);
                }
            }
            Kind::Actors => {
                let stamp = m
                    .msg("header")
                    .and_then(|h| h.stamp_ns("stamp"))
                    .map_err(e)?;
                let ids: Vec<i32> = m.ints("id").map_err(e)?.iter().map(|&x| x as i32).collect();
                let f = |n: &str| {
                    m.floats(n)
                        .map(|v| v.iter().map(|x| *x as f32).collect::<Vec<f32>>())
                        .map_err(e)
                };
                let (x, y, vx, vy) = (f("x")?, f("y")?, f("vx")?, f("vy")?);
                let b = m.bytes("behaviour").map_err(e)?;
                let n = ids.len();
                if [x.len(), y.len(), vx.len(), vy.len(), b.len()]
                    .iter()
                    .any(|&k| k != n)
                {
                    return Err("actor arrays of different lengths".into());
                }
                self.actors.stamp_ns.extend(std::iter::repeat_n(stamp, n));
                self.actors.id.extend(ids);
                self.actors.x.extend(x);
                self.actors.y.extend(y);
                self.actors.vx.extend(vx);
                self.actors.vy.extend(vy);
                self.actors.behaviour.extend(b.iter().map(|v| *v as i8));
            }
        }
        Ok(())
    }

    /// Hands the ready frames of one lidar topic to the writer thread, a row group at a time:
    /// full groups only while reading, everything `at_end`.
    fn flush_lidar(&mut self, topic: &str, at_end: bool) {
        loop {
            let Some(stream) = self.lidar.get_mut(topic) else {
                return;
            };
            let take = stream.ready.len().min(FRAMES_PER_GROUP);
            if take == 0 || (take < FRAMES_PER_GROUP && !at_end) {
                return;
            }
            let frames: Vec<Frame> = stream.ready.drain(..take).collect();
            let first = stream.frames.frame.len() as i32;
            for (k, f) in frames.iter().enumerate() {
                stream.frames.frame.push(first + k as i32);
                stream.frames.stamp_ns.push(f.cloud.stamp_ns);
                stream.frames.log_time_ns.push(f.log_time);
                stream.frames.frame_id.push(f.cloud.frame_id.clone());
                stream.frames.point_count.push(f.cloud.x.len() as i32);
                stream.frames.points_dropped.push(f.cloud.dropped as i32);
                stream.points += f.cloud.x.len() as i64;
                stream.dropped += f.cloud.dropped as i64;
            }
            if self.write_error.is_some() {
                continue;
            }
            let (part, groups) = match stream.file {
                Some(f) => f,
                None => {
                    self.part += 1;
                    (self.part - 1, 0)
                }
            };
            let last = groups + 1 == GROUPS_PER_FILE || (at_end && stream.ready.is_empty());
            stream.file = (!last).then_some((part, groups + 1));
            let job = WriteJob {
                topic: topic.to_string(),
                part,
                first,
                frames,
                last,
            };
            let sent = self.lidar_writer.as_ref().map(|w| w.send(job).is_ok());
            if sent != Some(true) {
                self.write_error = Some(IngestError::Unreadable {
                    path: self.session.clone(),
                    msg: "the lidar_points writer stopped".into(),
                });
            }
        }
    }
}

impl Sink for SessionBuilder<'_> {
    fn channel(&mut self, id: u32, c: SourceChannel) {
        if let Some(kind) = kind_of(&c.ty, &c.topic) {
            let wire = match c.message_encoding.as_str() {
                "cdr" => Some(Wire::Cdr),
                "ros1" => Some(Wire::Ros1),
                _ => None,
            };
            // Schemaless channels and db3 bags without definitions use the built-in standard set.
            let text = if c.schema.is_empty() {
                crate::ros::builtin::ros2msg_schema(&c.ty).unwrap_or_default()
            } else {
                String::from_utf8_lossy(&c.schema).into_owned()
            };
            match (wire, Schema::parse(&c.ty, &text)) {
                (Some(wire), Ok(schema)) => {
                    self.decoders.insert(
                        id,
                        Decoder {
                            kind,
                            schema: Arc::new(schema),
                            wire,
                            topic: c.topic.clone(),
                        },
                    );
                }
                (None, _) => {
                    self.notes.insert(format!(
                        "{}: message encoding {:?} is not decoded",
                        c.topic, c.message_encoding
                    ));
                }
                (_, Err(e)) => {
                    self.notes
                        .insert(format!("{}: schema not usable: {e}", c.topic));
                }
            }
        }
        self.cat.channel(id, c);
    }

    fn message(&mut self, id: u32, sequence: u32, log_time: i64, publish_time: i64, data: &[u8]) {
        self.cat.message(id, sequence, log_time, publish_time, data);
        let Some(d) = self.decoders.get(&id) else {
            return;
        };
        let (kind, schema, wire, topic) = (d.kind, d.schema.clone(), d.wire, d.topic.clone());
        let res = decode::decode(&schema, wire, data)
            .map_err(|e| e.to_string())
            .and_then(|m| {
                let root = m.root();
                self.decode_into(kind, &topic, &root, log_time)
            });
        match res {
            Ok(()) => self.cat.set_decoded(&topic),
            Err(e) => {
                self.dropped_messages += 1;
                self.notes.insert(format!(
                    "{topic}: message at log time {log_time} not decoded: {e}"
                ));
            }
        }
    }

    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) {
        self.cat.metadata(name, map);
    }

    fn profile(&mut self, profile: &str) {
        self.cat.profile(profile);
    }
}

/// Session ids whose `sessions` row is committed.
pub fn committed_sessions(wh: &Warehouse) -> Result<BTreeSet<String>, IngestError> {
    if wh.version(Table::Sessions)?.is_none() {
        return Ok(BTreeSet::new());
    }
    // Each session's row is one file under `data/<session>/`, so the Delta log alone names
    // the committed sessions: no Parquet file is opened (at 1,000 sessions, reading them was
    // most of the cost of ingesting one more; BENCHMARKS.md, "Scale").
    Ok(wh
        .files(Table::Sessions, None)?
        .iter()
        .map(|rel| crate::warehouse::session_of(rel).to_string())
        .filter(|s| !s.is_empty())
        .collect())
}

/// Removes files an interrupted ingest of `session` committed to data tables before its
/// `sessions` row (none in the normal case).
fn remove_orphans(wh: &Warehouse, session: &str) -> Result<(), IngestError> {
    let prefix = format!("data/{session}/");
    for t in Table::INGEST.into_iter().filter(|t| *t != Table::Sessions) {
        if wh.version(t)?.is_none() {
            continue;
        }
        let orphans: Vec<String> = wh
            .files(t, None)?
            .into_iter()
            .filter(|p| p.starts_with(&prefix))
            .collect();
        if !orphans.is_empty() {
            wh.commit(t, &[], &orphans)?;
        }
    }
    Ok(())
}

pub fn ingest_one(
    wh: &Warehouse,
    path: &Path,
    session: &str,
    opts: &IngestOptions,
) -> Result<InputReport, IngestError> {
    let pstr = path.display().to_string();
    let format = Format::detect(path).ok_or_else(|| IngestError::Unreadable {
        path: pstr.clone(),
        msg: "not an MCAP, ROS 1 bag or ROS 2 db3 file".into(),
    })?;
    let total = std::fs::metadata(path)
        .map_err(|e| IngestError::Io {
            path: pstr.clone(),
            source: e,
        })?
        .len();
    remove_orphans(wh, session)?;
    let attempt = format!("a{}", wh.attempts(Table::LidarPoints, session)?.len());
    // Reading and decoding on this thread, lidar_points encoding on a second one, handed over
    // a row group (10 frames) at a time through a channel of two.
    let (end, mut b) = std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let writer = std::thread::Builder::new()
            .name("lidar-writer".into())
            .spawn_scoped(scope, || write_lidar(wh, session, &attempt, rx))
            .map_err(|e| IngestError::Io {
                path: path.display().to_string(),
                source: e,
            })?;
        let mut b = SessionBuilder::new(wh, session, attempt.clone(), tx);
        let end = format.reader().read(path, total, &mut b);
        if !end.fatal {
            // Everything still buffered is complete now.
            let topics: Vec<String> = b.lidar.keys().cloned().collect();
            for t in &topics {
                if let Some(s) = b.lidar.get_mut(t) {
                    let rest: Vec<Frame> = s.pending.drain(..).collect();
                    s.ready.extend(rest);
                }
                b.flush_lidar(t, true);
            }
        }
        b.lidar_writer = None;
        match writer.join() {
            Ok(files) => {
                for (topic, r) in files {
                    match r {
                        Ok(f) => {
                            if let Some(s) = b.lidar.get_mut(&topic) {
                                s.staged.push(f);
                            }
                        }
                        Err(e) => b.write_error = Some(e.into()),
                    }
                }
            }
            Err(_) => {
                b.write_error = Some(IngestError::Unreadable {
                    path: path.display().to_string(),
                    msg: "the lidar_points writer thread panicked".into(),
                })
            }
        }
        Ok::<_, IngestError>((end, b))
    })?;
    let discard = |wh: &Warehouse| {
        for t in Table::INGEST {
            wh.discard(t, &format!("data/{session}/{attempt}"));
        }
    };
    if end.fatal {
        discard(wh);
        return Err(IngestError::Unreadable {
            path: pstr,
            msg: end.errors.join("; "),
        });
    }
    // PointCloud2 topics are the lidar; a log without one falls back to its LaserScan topics
    // (a planar lidar), and the choice and its errors work the same for either.
    let of_type = |ty: &str| -> Vec<String> {
        b.cat
            .rows()
            .into_iter()
            .filter(|r| normalize_type_name(&r.ty) == ty)
            .map(|r| r.topic)
            .collect()
    };
    let clouds = of_type("sensor_msgs/PointCloud2");
    let scans = of_type("sensor_msgs/LaserScan");
    let candidates: Vec<String> = match &opts.lidar_topic {
        Some(t) if scans.contains(t) => scans.clone(),
        _ if clouds.is_empty() => scans.clone(),
        _ => clouds.clone(),
    };
    let lidar_topic = match &opts.lidar_topic {
        Some(t) if candidates.contains(t) => Some(t.clone()),
        Some(t) => {
            discard(wh);
            return Err(IngestError::NoSuchLidar {
                path: pstr,
                topic: t.clone(),
                candidates: candidates.join(", "),
            });
        }
        None if candidates.len() > 1 => {
            discard(wh);
            return Err(IngestError::AmbiguousLidar {
                path: pstr,
                candidates: candidates.join(", "),
            });
        }
        None => candidates.first().cloned(),
    };
    if lidar_topic.is_none() {
        b.notes.insert(
            "no PointCloud2 or LaserScan lidar topic: lidar tables get no rows for this session"
                .into(),
        );
    } else if clouds.is_empty() {
        b.notes.insert(format!(
            "lidar is the LaserScan topic {}: a planar cloud (z = 0, ring 0)",
            lidar_topic.as_deref().unwrap_or("")
        ));
    }
    let lidar = lidar_topic.as_ref().and_then(|t| b.lidar.remove(t));
    let session_s = session.to_string();
    let mut staged: Vec<Staged> = Vec::new();
    let rows = b.cat.rows();
    if !rows.is_empty() {
        staged.extend(b.stage(
            Table::Topics,
            &mut std::iter::once(tables::topics_batch(&session_s, &rows)),
        ));
    }
    let (mut frames, mut points, mut pdrop) = (0i64, 0i64, 0i64);
    if let Some(l) = &lidar {
        frames = l.frames.frame.len() as i64;
        points = l.points;
        pdrop = l.dropped;
        staged.extend(b.stage(
            Table::LidarFrames,
            &mut std::iter::once(l.frames.batch(&session_s)),
        ));
        staged.extend(l.staged.iter().cloned());
    }
    if !b.odom.stamp_ns.is_empty() {
        let batch = b.odom.batch(&session_s);
        staged.extend(b.stage(Table::Odometry, &mut std::iter::once(batch)));
    }
    if !b.tf.stamp_ns.is_empty() {
        let batch = b.tf.batch(&session_s);
        staged.extend(b.stage(Table::Transforms, &mut std::iter::once(batch)));
    }
    if !b.actors.id.is_empty() {
        let batch = b.actors.batch(&session_s);
        staged.extend(b.stage(Table::Actors, &mut std::iter::once(batch)));
    }
    // Files of lidar topics that were not chosen are never committed.
    for s in b.lidar.values() {
        for f in &s.staged {
            wh.discard(Table::LidarPoints, &f.rel_path);
        }
    }
    if let Some(e) = b.write_error.take() {
        discard(wh);
        return Err(e);
    }
    let lossy = !end.errors.is_empty() || b.dropped_messages > 0;
    let mut notes: Vec<String> = b.notes.iter().cloned().collect();
    notes.extend(end.errors.iter().cloned());
    let topic_counts: BTreeMap<&str, i64> =
        rows.iter().map(|r| (r.topic.as_str(), r.count)).collect();
    let row = tables::SessionRow {
        session_id: session_s.clone(),
        source_path: pstr.clone(),
        format: format.name().into(),
        profile: if b.cat.profile.is_empty() {
            match format {
                Format::Bag => "ros1".into(),
                Format::Db3 => "ros2".into(),
                Format::Mcap => String::new(),
            }
        } else {
            b.cat.profile.clone()
        },
        start_ns: b.cat.start,
        end_ns: b.cat.end,
        messages: b.cat.messages,
        topic_counts: serde_json::to_string(&topic_counts).unwrap_or_default(),
        status: if lossy { "lossy" } else { "clean" }.into(),
        messages_dropped: b.dropped_messages,
        bytes_unread: end.bytes_unread as i64,
        bytes_total: total as i64,
        error: end.errors.first().cloned(),
        lidar_topic: lidar_topic.clone(),
        lidar_frames: frames,
        lidar_points: points,
        points_dropped: pdrop,
        notes: (!notes.is_empty()).then(|| notes.join("\n")),
        sogm_version: env!("CARGO_PKG_VERSION").into(),
    };
    let sess = b.stage(Table::Sessions, &mut std::iter::once(row.batch()));
    if let Some(e) = b.write_error.take() {
        discard(wh);
        return Err(e);
    }
    // Commit data tables, then the sessions row that makes the session visible.
    let mut by_table: BTreeMap<Table, Vec<Staged>> = BTreeMap::new();
    for s in staged {
        by_table.entry(s.table).or_default().push(s);
    }
    for (t, files) in &by_table {
        wh.commit(*t, files, &[])?;
    }
    if let Some(s) = sess {
        wh.commit(Table::Sessions, &[s], &[])?;
    }
    Ok(InputReport {
        path: pstr,
        session_id: Some(session_s),
        status: row.status.clone(),
        messages: row.messages,
        lidar_frames: frames,
        lidar_points: points,
        error: row.error.clone(),
        note: row.notes.clone(),
    })
}
