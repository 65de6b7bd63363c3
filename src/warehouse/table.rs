//! The tables of the warehouse and their schemas, declared in `schemas/<table>.json` and
//! compiled in: names, Arrow schemas (whole and as written to Parquet, without partition
//! columns), partition columns and row-group sizes.

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::Deserialize;
use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

/// The tables of the warehouse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Table {
    Sessions,
    Topics,
    LidarFrames,
    LidarPoints,
    Odometry,
    Transforms,
    Actors,
    Poses,
    MapPoints,
    PermanentMap,
    Labels,
    AnnotationRuns,
    Frames2d,
    Runs,
    RiskMaps,
}

#[derive(Debug, Deserialize)]
struct SchemaFile {
    table: String,
    schema_version: u32,
    fields: Vec<FieldSpec>,
    #[serde(default)]
    partition_by: Vec<String>,
}

#[derive(Debug, Deserialize)]
struct FieldSpec {
    name: String,
    #[serde(rename = "type")]
    ty: String,
    nullable: bool,
}

impl Table {
    pub const ALL: [Table; 15] = [
        Table::Sessions,
        Table::Topics,
        Table::LidarFrames,
        Table::LidarPoints,
        Table::Odometry,
        Table::Transforms,
        Table::Actors,
        Table::Poses,
        Table::MapPoints,
        Table::PermanentMap,
        Table::Labels,
        Table::AnnotationRuns,
        Table::Frames2d,
        Table::Runs,
        Table::RiskMaps,
    ];
    /// Tables written by `ingest`, one session per commit.
    pub const INGEST: [Table; 7] = [
        Table::Sessions,
        Table::Topics,
        Table::LidarFrames,
        Table::LidarPoints,
        Table::Odometry,
        Table::Transforms,
        Table::Actors,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Table::Sessions => "sessions",
            Table::Topics => "topics",
            Table::LidarFrames => "lidar_frames",
            Table::LidarPoints => "lidar_points",
            Table::Odometry => "odometry",
            Table::Transforms => "transforms",
            Table::Actors => "actors",
            Table::Poses => "poses",
            Table::MapPoints => "map_points",
            Table::PermanentMap => "permanent_map",
            Table::Labels => "labels",
            Table::AnnotationRuns => "annotation_runs",
            Table::Frames2d => "frames_2d",
            Table::Runs => "runs",
            Table::RiskMaps => "risk_maps",
        }
    }

    /// The table of a name as `name()` spells it.
    pub fn from_name(name: &str) -> Option<Table> {
        Table::ALL.into_iter().find(|t| t.name() == name)
    }

    fn declaration(self) -> &'static str {
        match self {
            Table::Sessions => include_str!("../../schemas/sessions.json"),
            Table::Topics => include_str!("../../schemas/topics.json"),
            Table::LidarFrames => include_str!("../../schemas/lidar_frames.json"),
            Table::LidarPoints => include_str!("../../schemas/lidar_points.json"),
            Table::Odometry => include_str!("../../schemas/odometry.json"),
            Table::Transforms => include_str!("../../schemas/transforms.json"),
            Table::Actors => include_str!("../../schemas/actors.json"),
            Table::Poses => include_str!("../../schemas/poses.json"),
            Table::MapPoints => include_str!("../../schemas/map_points.json"),
            Table::PermanentMap => include_str!("../../schemas/permanent_map.json"),
            Table::Labels => include_str!("../../schemas/labels.json"),
            Table::AnnotationRuns => include_str!("../../schemas/annotation_runs.json"),
            Table::Frames2d => include_str!("../../schemas/frames_2d.json"),
            Table::Runs => include_str!("../../schemas/runs.json"),
            Table::RiskMaps => include_str!("../../schemas/risk_maps.json"),
        }
    }

    /// The table's declaration in `schemas/`, parsed once per process.
    fn declared(self) -> &'static Declared {
        static CACHE: OnceLock<Vec<Declared>> = OnceLock::new();
        let all = CACHE.get_or_init(|| {
            Table::ALL
                .iter()
                .map(|t| parse_declaration(t.declaration()))
                .collect()
        });
        let i = Table::ALL.iter().position(|t| *t == self).unwrap_or(0);
        &all[i]
    }

    /// Arrow schema of the table, from its declaration in `schemas/`.
    pub fn schema(self) -> SchemaRef {
        self.declared().schema.clone()
    }

    /// Delta partition columns: their values live in the log, not in the Parquet files.
    pub fn partition_columns(self) -> Vec<String> {
        self.declared().partition_by.clone()
    }

    /// Schema of the Parquet files: the table schema without its partition columns.
    pub fn file_schema(self) -> SchemaRef {
        self.declared().file_schema.clone()
    }

    pub fn schema_version(self) -> u32 {
        self.declared().version
    }

    /// Rows per row group: lidar points are grouped by frames (see `ingest::session::SessionBuilder::flush_lidar`), the small
    /// tables by a row count that keeps one session in a handful of groups.
    pub(super) fn row_group_rows(self) -> usize {
        match self {
            Table::LidarPoints
            | Table::Labels
            | Table::MapPoints
            | Table::PermanentMap
            | Table::Frames2d
            | Table::RiskMaps => 1 << 20,
            _ => 64 * 1024,
        }
    }
}

/// A parsed table declaration.
struct Declared {
    schema: SchemaRef,
    file_schema: SchemaRef,
    partition_by: Vec<String>,
    version: u32,
}

fn parse_declaration(text: &str) -> Declared {
    // The declarations are compiled in and covered by a test; a broken one is a build defect.
    let f: SchemaFile = serde_json::from_str(text).unwrap_or(SchemaFile {
        table: String::new(),
        schema_version: 0,
        fields: vec![],
        partition_by: vec![],
    });
    let fields: Vec<Field> = f
        .fields
        .iter()
        .map(|s| {
            let ty = match s.ty.as_str() {
                "utf8" => DataType::Utf8,
                "bool" => DataType::Boolean,
                "int8" => DataType::Int8,
                "int16" => DataType::Int16,
                "int32" => DataType::Int32,
                "int64" => DataType::Int64,
                "float32" => DataType::Float32,
                "float64" => DataType::Float64,
                _ => DataType::Null,
            };
            Field::new(&s.name, ty, s.nullable)
        })
        .collect();
    let mut meta = HashMap::new();
    meta.insert("sogm.table".to_string(), f.table.clone());
    meta.insert(
        "sogm.schema_version".to_string(),
        f.schema_version.to_string(),
    );
    let file_fields: Vec<Field> = fields
        .iter()
        .filter(|x| !f.partition_by.contains(x.name()))
        .cloned()
        .collect();
    Declared {
        file_schema: Arc::new(Schema::new(file_fields).with_metadata(meta.clone())),
        schema: Arc::new(Schema::new(fields).with_metadata(meta)),
        partition_by: f.partition_by,
        version: f.schema_version,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_declared_schema_parses_with_known_types() {
        for t in Table::ALL {
            let s = t.schema();
            assert!(!s.fields().is_empty(), "{}", t.name());
            assert!(
                s.fields().iter().all(|f| f.data_type() != &DataType::Null),
                "{}: unknown type",
                t.name()
            );
            assert_eq!(
                s.metadata().get("sogm.table").map(String::as_str),
                Some(t.name())
            );
            // Every table is per session but the stage runs, which span sessions.
            if t != Table::Runs {
                assert_eq!(s.field(0).name(), "session_id");
            }
            assert!(t.schema_version() >= 1);
        }
    }
}
