//! The [`SessionBuilder`], the ingest sink: decodes the message types sogm knows into table
//! columns and hands lidar frames to the writer thread (see `lidar`) while the log is read.

use super::catalogue::Catalogue;
use super::lidar::{FRAMES_PER_GROUP, Frame, GROUPS_PER_FILE, LidarStream, WriteJob};
use crate::ingest::pointcloud;
use crate::ingest::tables;
use crate::ingest::{IngestError, Sink, SourceChannel};
use crate::ros::decode::{self, View, Wire};
use crate::ros::msgdef::{Schema, normalize_type_name};
use crate::warehouse::{Staged, Table, Warehouse};
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::Arc;
use std::sync::mpsc::SyncSender;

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

/// The ingest sink.
pub struct SessionBuilder<'w> {
    wh: &'w Warehouse,
    session: String,
    attempt: String,
    part: usize,
    pub cat: Catalogue,
    decoders: HashMap<u32, Decoder>,
    pub(super) lidar: BTreeMap<String, LidarStream>,
    truth: HashMap<i64, (Vec<i8>, Vec<i32>)>,
    pub(super) odom: tables::Odometry,
    pub(super) tf: tables::Transforms,
    pub(super) actors: tables::Actors,
    pub(super) dropped_messages: i64,
    pub(super) notes: BTreeSet<String>,
    pub(super) write_error: Option<IngestError>,
    /// Lidar files go to the writer thread (`write_lidar`); `None` once the read is over.
    pub(super) lidar_writer: Option<SyncSender<WriteJob>>,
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
    pub(super) fn new(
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

    pub(super) fn stage(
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
    pub(super) fn flush_lidar(&mut self, topic: &str, at_end: bool) {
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
