//! Turns one log into one warehouse session: reads it through the [`SessionBuilder`] (which
//! fills the [`Catalogue`] and stages Parquet files while reading), chooses the lidar topic, and
//! commits the tables in order, `sessions` last.

mod builder;
mod catalogue;
mod lidar;

pub use builder::SessionBuilder;
pub use catalogue::Catalogue;

use super::tables;
use super::{Format, IngestError, IngestOptions, InputReport, InputStatus};
use crate::ros::msgdef::normalize_type_name;
use crate::warehouse::{Staged, Table, Warehouse};
use lidar::{Frame, write_lidar};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Session ids whose `sessions` row is committed.
pub fn committed_sessions(wh: &Warehouse) -> Result<BTreeSet<String>, IngestError> {
    // The Delta log's file paths name the sessions not yet compacted, and a compacted file's
    // session column the others: no per-session Parquet file is opened (at 1,000 sessions,
    // reading them was most of the cost of ingesting one more; BENCHMARKS.md, "Scale").
    Ok(wh.committed_sessions()?)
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
    let status = if !end.errors.is_empty() || b.dropped_messages > 0 {
        InputStatus::Lossy
    } else {
        InputStatus::Clean
    };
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
        status: status.as_str().into(),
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
        status,
        messages: row.messages,
        lidar_frames: frames,
        lidar_points: points,
        error: row.error.clone(),
        note: row.notes.clone(),
    })
}
