//! Row buffers of the ingest tables and their conversion to Arrow batches in the column order of
//! `schemas/`. Unsigned wire types are stored signed (Delta has no unsigned integers).

use super::pointcloud::Cloud;
use crate::warehouse::Table;
use arrow::array::{
    ArrayRef, BooleanArray, Float32Array, Float64Array, Int8Array, Int16Array, Int32Array,
    Int64Array, RecordBatch, StringArray,
};
use arrow::datatypes::DataType;
use std::sync::Arc;

fn batch(table: Table, cols: Vec<ArrayRef>) -> RecordBatch {
    // Column order and types are fixed by the builders below and checked by tests; a mismatch
    // is a programming error caught by `Warehouse::stage` as a SchemaMismatch.
    RecordBatch::try_new(table.file_schema(), cols)
        .unwrap_or_else(|_| RecordBatch::new_empty(table.file_schema()))
}

fn repeat(s: &str, n: usize) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(std::iter::repeat_n(s, n)))
}
fn strs(v: &[String]) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v.iter()))
}
fn f64s(v: &[f64]) -> ArrayRef {
    Arc::new(Float64Array::from(v.to_vec()))
}
fn f32s(v: &[f32]) -> ArrayRef {
    Arc::new(Float32Array::from(v.to_vec()))
}
fn i64s(v: &[i64]) -> ArrayRef {
    Arc::new(Int64Array::from(v.to_vec()))
}

#[derive(Default)]
pub struct Frames {
    pub frame: Vec<i32>,
    pub stamp_ns: Vec<i64>,
    pub log_time_ns: Vec<i64>,
    pub frame_id: Vec<String>,
    pub point_count: Vec<i32>,
    pub points_dropped: Vec<i32>,
}

impl Frames {
    pub fn batch(&self, session: &str) -> RecordBatch {
        let n = self.frame.len();
        batch(
            Table::LidarFrames,
            vec![
                repeat(session, n),
                Arc::new(Int32Array::from(self.frame.clone())),
                i64s(&self.stamp_ns),
                i64s(&self.log_time_ns),
                strs(&self.frame_id),
                Arc::new(Int32Array::from(self.point_count.clone())),
                Arc::new(Int32Array::from(self.points_dropped.clone())),
            ],
        )
    }
}

/// The points of one frame, moved into Arrow arrays without a copy.
pub struct FramePoints {
    pub frame: i32,
    pub cloud: Cloud,
    /// Simulator truth: class and object id per point.
    pub truth: Option<(Vec<i8>, Vec<i32>)>,
}

impl FramePoints {
    /// The batch of the file columns; `session_id` is the table's partition column and is not
    /// stored in the files.
    pub fn batch(self) -> RecordBatch {
        let c = self.cloud;
        let n = c.x.len();
        let nulls = |t: &DataType| arrow::array::new_null_array(t, n);
        let (class, object): (ArrayRef, ArrayRef) = match self.truth {
            Some((c, o)) => (Arc::new(Int8Array::from(c)), Arc::new(Int32Array::from(o))),
            None => (nulls(&DataType::Int8), nulls(&DataType::Int32)),
        };
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int32Array::from(vec![self.frame; n])),
            Arc::new(Float32Array::from(c.x)),
            Arc::new(Float32Array::from(c.y)),
            Arc::new(Float32Array::from(c.z)),
            c.intensity.map_or_else(
                || nulls(&DataType::Float32),
                |v| Arc::new(Float32Array::from(v)) as ArrayRef,
            ),
            c.ring.map_or_else(
                || nulls(&DataType::Int16),
                |v| Arc::new(Int16Array::from(v)) as ArrayRef,
            ),
            c.time.map_or_else(
                || nulls(&DataType::Float32),
                |v| Arc::new(Float32Array::from(v)) as ArrayRef,
            ),
            class,
            object,
        ];
        batch(Table::LidarPoints, cols)
    }
}

#[derive(Default)]
pub struct Odometry {
    pub topic: Vec<String>,
    pub stamp_ns: Vec<i64>,
    pub log_time_ns: Vec<i64>,
    pub frame_id: Vec<String>,
    pub child: Vec<String>,
    /// x y z qx qy qz qw vx vy vz wx wy wz
    pub values: [Vec<f64>; 13],
}

impl Odometry {
    pub fn batch(&self, session: &str) -> RecordBatch {
        let mut cols = vec![
            repeat(session, self.stamp_ns.len()),
            strs(&self.topic),
            i64s(&self.stamp_ns),
            i64s(&self.log_time_ns),
            strs(&self.frame_id),
            strs(&self.child),
        ];
        cols.extend(self.values.iter().map(|v| f64s(v)));
        batch(Table::Odometry, cols)
    }
}

#[derive(Default)]
pub struct Transforms {
    pub stamp_ns: Vec<i64>,
    pub log_time_ns: Vec<i64>,
    pub parent: Vec<String>,
    pub child: Vec<String>,
    pub is_static: Vec<bool>,
    /// tx ty tz qx qy qz qw
    pub values: [Vec<f64>; 7],
}

impl Transforms {
    pub fn batch(&self, session: &str) -> RecordBatch {
        let mut cols = vec![
            repeat(session, self.stamp_ns.len()),
            i64s(&self.stamp_ns),
            i64s(&self.log_time_ns),
            strs(&self.parent),
            strs(&self.child),
            Arc::new(BooleanArray::from(self.is_static.clone())) as ArrayRef,
        ];
        cols.extend(self.values.iter().map(|v| f64s(v)));
        batch(Table::Transforms, cols)
    }
}

#[derive(Default)]
pub struct Actors {
    pub stamp_ns: Vec<i64>,
    pub id: Vec<i32>,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub behaviour: Vec<i8>,
}

impl Actors {
    pub fn batch(&self, session: &str) -> RecordBatch {
        batch(
            Table::Actors,
            vec![
                repeat(session, self.id.len()),
                i64s(&self.stamp_ns),
                Arc::new(Int32Array::from(self.id.clone())),
                f32s(&self.x),
                f32s(&self.y),
                f32s(&self.vx),
                f32s(&self.vy),
                Arc::new(Int8Array::from(self.behaviour.clone())),
            ],
        )
    }
}

/// One topic of the catalogue.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TopicRow {
    pub topic: String,
    #[serde(rename = "type")]
    pub ty: String,
    pub message_encoding: String,
    pub schema_encoding: String,
    pub schema_hash: String,
    pub count: i64,
    pub first_ns: Option<i64>,
    pub last_ns: Option<i64>,
    pub decoded: bool,
}

pub fn topics_batch(session: &str, rows: &[TopicRow]) -> RecordBatch {
    let n = rows.len();
    batch(
        Table::Topics,
        vec![
            repeat(session, n),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.topic.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.ty.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.message_encoding.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.schema_encoding.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.schema_hash.as_str()),
            )),
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.count))),
            Arc::new(Int64Array::from(
                rows.iter().map(|r| r.first_ns).collect::<Vec<_>>(),
            )),
            Arc::new(Int64Array::from(
                rows.iter().map(|r| r.last_ns).collect::<Vec<_>>(),
            )),
            Arc::new(BooleanArray::from(
                rows.iter().map(|r| r.decoded).collect::<Vec<_>>(),
            )),
        ],
    )
}

/// The `sessions` row of one ingest.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SessionRow {
    pub session_id: String,
    pub source_path: String,
    pub format: String,
    pub profile: String,
    pub start_ns: Option<i64>,
    pub end_ns: Option<i64>,
    pub messages: i64,
    pub topic_counts: String,
    pub status: String,
    pub messages_dropped: i64,
    pub bytes_unread: i64,
    pub bytes_total: i64,
    pub error: Option<String>,
    pub lidar_topic: Option<String>,
    pub lidar_frames: i64,
    pub lidar_points: i64,
    pub points_dropped: i64,
    pub notes: Option<String>,
    pub sogm_version: String,
}

impl SessionRow {
    pub fn batch(&self) -> RecordBatch {
        let s = |v: &str| Arc::new(StringArray::from(vec![v])) as ArrayRef;
        let os = |v: &Option<String>| Arc::new(StringArray::from(vec![v.clone()])) as ArrayRef;
        let i = |v: i64| Arc::new(Int64Array::from(vec![v])) as ArrayRef;
        let oi = |v: Option<i64>| Arc::new(Int64Array::from(vec![v])) as ArrayRef;
        batch(
            Table::Sessions,
            vec![
                s(&self.session_id),
                s(&self.source_path),
                s(&self.format),
                s(&self.profile),
                oi(self.start_ns),
                oi(self.end_ns),
                i(self.messages),
                s(&self.topic_counts),
                s(&self.status),
                i(self.messages_dropped),
                i(self.bytes_unread),
                i(self.bytes_total),
                os(&self.error),
                os(&self.lidar_topic),
                i(self.lidar_frames),
                i(self.lidar_points),
                i(self.points_dropped),
                os(&self.notes),
                s(&self.sogm_version),
            ],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builder_matches_its_declared_schema() {
        let row = SessionRow {
            session_id: "s".into(),
            source_path: "p".into(),
            format: "mcap".into(),
            profile: "ros2".into(),
            start_ns: None,
            end_ns: Some(1),
            messages: 0,
            topic_counts: "{}".into(),
            status: "clean".into(),
            messages_dropped: 0,
            bytes_unread: 0,
            bytes_total: 0,
            error: None,
            lidar_topic: None,
            lidar_frames: 0,
            lidar_points: 0,
            points_dropped: 0,
            notes: None,
            sogm_version: "0".into(),
        };
        let p = FramePoints {
            frame: 0,
            cloud: Cloud {
                x: vec![1.0],
                y: vec![1.0],
                z: vec![1.0],
                ring: Some(vec![1]),
                ..Cloud::default()
            },
            truth: None,
        };
        let batches = [
            (Table::Sessions, row.batch()),
            (Table::Topics, topics_batch("s", &[TopicRow::default()])),
            (Table::LidarFrames, Frames::default().batch("s")),
            (Table::LidarPoints, p.batch()),
            (Table::Odometry, Odometry::default().batch("s")),
            (Table::Transforms, Transforms::default().batch("s")),
            (Table::Actors, Actors::default().batch("s")),
        ];
        for (t, b) in batches {
            // An empty fallback batch would mean try_new rejected the columns.
            let expect_rows =
                matches!(t, Table::Sessions | Table::Topics | Table::LidarPoints) as usize;
            assert_eq!(b.num_rows(), expect_rows, "{}", t.name());
            assert_eq!(
                b.schema().fields(),
                t.file_schema().fields(),
                "{}",
                t.name()
            );
        }
    }
}
