//! A query's result (`query::QueryResult`) as `sogm query` hands it out: its rows as JSON, CSV
//! or an aligned text table, as Parquet, or the selection a dataset snapshot keeps.

use super::query::{QueryError, QueryResult};
use polars::prelude::*;
use std::path::Path;

/// The selected sessions, and the (session, frame) pairs when the result has frames.
pub type Selection = (Vec<String>, Option<Vec<(String, i64)>>);

impl QueryResult {
    /// Its size and the table versions it read, as `sogm query` logs them.
    pub fn log_line(&self) -> String {
        format!(
            "query: {} rows × {} columns (read at {})",
            self.frame.height(),
            self.frame.width(),
            self.versions
                .iter()
                .map(|(t, v)| format!("{t}@{v}"))
                .collect::<Vec<_>>()
                .join(" ")
        )
    }

    /// The selection for a snapshot: its sessions, and its frames when it has them.
    pub fn selection(&self) -> Result<Selection, QueryError> {
        let df = &self.frame;
        let sessions = df.column("session_id").map_err(|_| {
            QueryError::Usage(
                "--save-as needs a session_id column in the result (and a frame column to select frames)"
                    .into(),
            )
        })?;
        let sessions = sessions.cast(&DataType::String)?;
        let sessions = sessions.str()?;
        let frames = match df.column("frame") {
            Ok(f) => Some(f.cast(&DataType::Int64)?),
            Err(_) => None,
        };
        let mut out_s = Vec::new();
        let mut out_f = frames.as_ref().map(|_| Vec::new());
        for i in 0..df.height() {
            let Some(s) = sessions.get(i) else { continue };
            out_s.push(s.to_string());
            if let (Some(f), Some(out)) = (&frames, out_f.as_mut())
                && let Some(fr) = f.i64()?.get(i)
            {
                out.push((s.to_string(), fr));
            }
        }
        Ok((out_s, out_f))
    }

    /// The rows as `format`: json (an array of rows), csv, or else a text table.
    pub fn text(&self, format: &str) -> Result<String, QueryError> {
        let df = &self.frame;
        let rows = super::query::rows_json(df)?;
        let names: Vec<String> = df
            .get_column_names()
            .iter()
            .map(|n| n.to_string())
            .collect();
        Ok(match format {
            "json" => serde_json::Value::Array(rows).to_string() + "\n",
            "csv" => {
                let mut s = names.join(",") + "\n";
                for r in &rows {
                    s += &names
                        .iter()
                        .map(|n| csv_field(&r[n]))
                        .collect::<Vec<_>>()
                        .join(",");
                    s += "\n";
                }
                s
            }
            _ => text_table(&names, &rows),
        })
    }

    /// Writes the rows to a Parquet file.
    pub fn write_parquet(&mut self, out: &Path) -> Result<(), QueryError> {
        let f = std::fs::File::create(out)
            .map_err(|e| QueryError::Usage(format!("--out {}: {e}", out.display())))?;
        ParquetWriter::new(f)
            .finish(&mut self.frame)
            .map_err(|e| QueryError::Usage(format!("writing {}: {e}", out.display())))?;
        Ok(())
    }
}

fn csv_field(v: &serde_json::Value) -> String {
    let s = match v {
        serde_json::Value::Null => return String::new(),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

fn text_table(names: &[String], rows: &[serde_json::Value]) -> String {
    let cell = |v: &serde_json::Value| match v {
        serde_json::Value::Null => "null".to_string(),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| names.iter().map(|n| cell(&r[n])).collect())
        .collect();
    let width: Vec<usize> = names
        .iter()
        .enumerate()
        .map(|(i, n)| {
            cells
                .iter()
                .map(|r| r[i].chars().count())
                .chain([n.len()])
                .max()
                .unwrap_or(0)
                .min(100)
        })
        .collect();
    let line = |vals: &[String]| {
        vals.iter()
            .zip(&width)
            .map(|(v, w)| {
                let v: String = v.chars().take(*w).collect();
                format!("{v:<w$}")
            })
            .collect::<Vec<_>>()
            .join("  ")
            .trim_end()
            .to_string()
    };
    let mut s = line(names) + "\n";
    s += &line(&width.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>());
    s += "\n";
    for r in &cells {
        s += &line(r);
        s += "\n";
    }
    s
}
