//! Stage keys and the `runs` table: what every pipeline stage read, wrote and was run with.
//!
//! A stage run is keyed by BLAKE3 over a length-prefixed encoding of the stage name, the code
//! version (crate version and git commit), the resolved parameters (canonical JSON) and the
//! exact versions of its inputs. `sogm run` skips a stage whose key matches an earlier run that
//! ran, as long as the outputs that run recorded are still the current ones (nobody rewrote them
//! since). Each run is one row of `runs`, committed when the stage ends, so a killed stage
//! leaves no row and reruns.

use crate::warehouse::{Table, Warehouse, WarehouseError, column};
use arrow::array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum LineageError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error("table runs: {0}")]
    Corrupt(String),
    #[error("{0}")]
    NotFound(String),
}

/// The crate version and the git commit it was built from.
pub fn code_version() -> String {
    format!("{}+{}", env!("CARGO_PKG_VERSION"), git_commit())
}

pub fn git_commit() -> &'static str {
    env!("SOGM_GIT_COMMIT")
}

/// Stage key: BLAKE3 (hex) over the length-prefixed stage, code version, parameters and inputs.
pub fn stage_key(
    stage: &str,
    params: &serde_json::Value,
    inputs: &BTreeMap<String, String>,
) -> String {
    let mut h = blake3::Hasher::new();
    let mut part = |b: &[u8]| {
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    };
    part(b"sogm-stage-key/1");
    part(stage.as_bytes());
    part(code_version().as_bytes());
    part(canonical(params).as_bytes());
    part(&(inputs.len() as u64).to_le_bytes());
    for (k, v) in inputs {
        part(k.as_bytes());
        part(v.as_bytes());
    }
    h.finalize().to_hex().to_string()
}

/// JSON with object keys sorted at every depth, so equal parameters give equal bytes.
fn canonical(v: &serde_json::Value) -> String {
    fn sort(v: &serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(m) => {
                let sorted: BTreeMap<&String, serde_json::Value> =
                    m.iter().map(|(k, v)| (k, sort(v))).collect();
                serde_json::Value::Object(sorted.into_iter().map(|(k, v)| (k.clone(), v)).collect())
            }
            serde_json::Value::Array(a) => serde_json::Value::Array(a.iter().map(sort).collect()),
            x => x.clone(),
        }
    }
    sort(v).to_string()
}

/// Current versions of `tables` as lineage inputs or outputs ("-" for a table never written):
/// each table's last version that changed its rows, so that a compaction reruns nothing.
pub fn versions(
    wh: &Warehouse,
    tables: &[Table],
) -> Result<BTreeMap<String, String>, LineageError> {
    let mut m = BTreeMap::new();
    for t in tables {
        m.insert(
            t.name().to_string(),
            wh.data_version(*t)?.map_or("-".into(), |v| v.to_string()),
        );
    }
    Ok(m)
}

/// What became of a stage run; stored in `runs` as its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    Ran,
    /// Reused an earlier run with the same key (`detail.same_as`), or had nothing to do.
    Skipped,
    Failed,
}

impl RunStatus {
    pub fn name(self) -> &'static str {
        match self {
            RunStatus::Ran => "ran",
            RunStatus::Skipped => "skipped",
            RunStatus::Failed => "failed",
        }
    }

    fn from_name(s: &str) -> Option<RunStatus> {
        [RunStatus::Ran, RunStatus::Skipped, RunStatus::Failed]
            .into_iter()
            .find(|r| r.name() == s)
    }
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One row of `runs`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunRecord {
    pub run_id: String,
    pub pipeline: String,
    pub stage: String,
    pub key: String,
    pub status: RunStatus,
    pub started_unix_ms: i64,
    pub seconds: f64,
    pub params: serde_json::Value,
    pub inputs: BTreeMap<String, String>,
    pub outputs: BTreeMap<String, String>,
    pub code_version: String,
    pub git_commit: String,
    pub warnings: Vec<String>,
    pub detail: serde_json::Value,
}

impl RunRecord {
    /// A record for a stage starting now.
    pub fn start(
        pipeline: &str,
        stage: &str,
        params: serde_json::Value,
        inputs: BTreeMap<String, String>,
    ) -> RunRecord {
        let key = stage_key(stage, &params, &inputs);
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as i64)
            .unwrap_or(0);
        RunRecord {
            run_id: format!("{stage}-{}-{now}", &key[..8]),
            pipeline: pipeline.into(),
            stage: stage.into(),
            key,
            status: RunStatus::Ran,
            started_unix_ms: now,
            seconds: 0.0,
            params,
            inputs,
            outputs: BTreeMap::new(),
            code_version: code_version(),
            git_commit: git_commit().into(),
            warnings: vec![],
            detail: serde_json::Value::Null,
        }
    }
}

/// Appends `r` to `runs` (one Delta commit).
pub fn record(wh: &Warehouse, r: &RunRecord) -> Result<(), LineageError> {
    let t = Table::Runs;
    let s = |v: &str| Arc::new(StringArray::from(vec![v.to_string()])) as ArrayRef;
    // Every JSON column holds plain data (maps, strings, numbers), so serialising cannot fail.
    fn j<T: Serialize>(v: &T) -> ArrayRef {
        Arc::new(StringArray::from(vec![
            serde_json::to_string(v).unwrap_or_default(),
        ]))
    }
    let cols: Vec<ArrayRef> = vec![
        s(&r.run_id),
        s(&r.pipeline),
        s(&r.stage),
        s(&r.key),
        s(r.status.name()),
        Arc::new(Int64Array::from(vec![r.started_unix_ms])),
        Arc::new(Float64Array::from(vec![r.seconds])),
        j(&r.params),
        j(&r.inputs),
        j(&r.outputs),
        s(&r.code_version),
        s(&r.git_commit),
        j(&r.warnings),
        j(&r.detail),
    ];
    let b = RecordBatch::try_new(t.file_schema(), cols)
        .map_err(|e| LineageError::Corrupt(e.to_string()))?;
    let staged = wh.stage(t, "runs", &r.run_id, 0, &mut std::iter::once(b))?;
    wh.commit(t, &[staged], &[])?;
    Ok(())
}

/// Every run, in commit order.
pub fn runs(wh: &Warehouse) -> Result<Vec<RunRecord>, LineageError> {
    let t = Table::Runs;
    if wh.version(t)?.is_none() {
        return Ok(vec![]);
    }
    let bad = |c: &str, e: serde_json::Error| LineageError::Corrupt(format!("column {c}: {e}"));
    let mut out = Vec::new();
    for b in wh.read(t, None)? {
        let st = |n: &str| column::<StringArray>(t, &b, n);
        let (id, pl, stage, key, status) = (
            st("run_id")?,
            st("pipeline")?,
            st("stage")?,
            st("key")?,
            st("status")?,
        );
        let (params, inputs, outputs, code, git, warn, detail) = (
            st("params")?,
            st("inputs")?,
            st("outputs")?,
            st("code_version")?,
            st("git_commit")?,
            st("warnings")?,
            st("detail")?,
        );
        let started = column::<Int64Array>(t, &b, "started_unix_ms")?;
        let secs = column::<Float64Array>(t, &b, "seconds")?;
        for i in 0..b.num_rows() {
            out.push(RunRecord {
                run_id: id.value(i).into(),
                pipeline: pl.value(i).into(),
                stage: stage.value(i).into(),
                key: key.value(i).into(),
                status: RunStatus::from_name(status.value(i)).ok_or_else(|| {
                    LineageError::Corrupt(format!(
                        "run {}: status {:?} is none of ran, skipped, failed",
                        id.value(i),
                        status.value(i)
                    ))
                })?,
                started_unix_ms: started.value(i),
                seconds: secs.value(i),
                params: serde_json::from_str(params.value(i)).map_err(|e| bad("params", e))?,
                inputs: serde_json::from_str(inputs.value(i)).map_err(|e| bad("inputs", e))?,
                outputs: serde_json::from_str(outputs.value(i)).map_err(|e| bad("outputs", e))?,
                code_version: code.value(i).into(),
                git_commit: git.value(i).into(),
                warnings: serde_json::from_str(warn.value(i)).map_err(|e| bad("warnings", e))?,
                detail: serde_json::from_str(detail.value(i)).map_err(|e| bad("detail", e))?,
            });
        }
    }
    // Files come back in path order; the start time (then the id) restores commit order.
    out.sort_by(|a, b| {
        a.started_unix_ms
            .cmp(&b.started_unix_ms)
            .then(a.run_id.cmp(&b.run_id))
    });
    Ok(out)
}

/// The latest run of `stage` with `key` that ran, if its outputs are still current: `current`
/// maps each recorded output to its value now.
pub fn reusable<'a>(
    all: &'a [RunRecord],
    stage: &str,
    key: &str,
    current: impl Fn(&str) -> Option<String>,
) -> Option<&'a RunRecord> {
    all.iter()
        .rev()
        .find(|r| r.stage == stage && r.key == key && r.status == RunStatus::Ran)
        .filter(|r| {
            r.outputs
                .iter()
                .all(|(k, v)| current(k).as_deref() == Some(v.as_str()))
        })
}

/// The lineage of a target (`table@version`, a model folder name or a run id) as a graph:
/// the run that produced it, then, for each of its inputs, the run that produced that, and so on.
#[derive(Debug, Clone, Serialize)]
pub struct Lineage {
    /// (artifact, producing run id or None when it was written outside a pipeline run).
    pub nodes: Vec<(String, Option<String>)>,
    pub runs: Vec<RunRecord>,
    /// (input artifact, run that read it).
    pub edges: Vec<(String, String)>,
}

pub fn lineage(wh: &Warehouse, target: &str) -> Result<Lineage, LineageError> {
    let all: Vec<RunRecord> = runs(wh)?
        .into_iter()
        .filter(|r| r.status == RunStatus::Ran)
        .collect();
    let producer = |artifact: &str| -> Option<&RunRecord> {
        let (name, ver) = artifact.split_once('@')?;
        all.iter()
            .rev()
            .find(|r| r.outputs.get(name).map(String::as_str) == Some(ver))
    };
    let root = if let Some(r) = all.iter().find(|r| r.run_id == target) {
        r.clone()
    } else if target.contains('@') {
        producer(target).cloned().ok_or_else(|| {
            LineageError::NotFound(format!("no pipeline run wrote {target} (see `sogm runs`)"))
        })?
    } else {
        producer(&format!("model@{target}"))
            .cloned()
            .ok_or_else(|| LineageError::NotFound(format!("{target:?} is neither a run id, a table@version nor a model of a pipeline run (see `sogm runs`)")))?
    };
    let mut out = Lineage {
        nodes: vec![],
        runs: vec![],
        edges: vec![],
    };
    let mut todo = vec![root];
    let mut seen = std::collections::BTreeSet::new();
    while let Some(r) = todo.pop() {
        if !seen.insert(r.run_id.clone()) {
            continue;
        }
        for (name, ver) in &r.inputs {
            let art = format!("{name}@{ver}");
            out.edges.push((art.clone(), r.run_id.clone()));
            let p = producer(&art).filter(|p| p.run_id != r.run_id);
            if !out.nodes.iter().any(|n| n.0 == art) {
                out.nodes.push((art, p.map(|p| p.run_id.clone())));
            }
            if let Some(p) = p {
                todo.push(p.clone());
            }
        }
        out.runs.push(r);
    }
    Ok(out)
}

impl Lineage {
    /// The graph in Graphviz DOT: runs are boxes, artifacts ellipses.
    pub fn dot(&self) -> String {
        let q = |s: &str| format!("\"{}\"", s.replace('"', "'"));
        let mut s = String::from("digraph lineage {\n  rankdir=LR;\n");
        for r in &self.runs {
            s += &format!(
                "  {} [shape=box label={}];\n",
                q(&r.run_id),
                q(&format!("{}\\n{}", r.stage, &r.key[..12]))
            );
            for (name, ver) in &r.outputs {
                s += &format!("  {} -> {};\n", q(&r.run_id), q(&format!("{name}@{ver}")));
            }
        }
        for (art, run) in &self.edges {
            s += &format!("  {} -> {};\n", q(art), q(run));
        }
        s + "}\n"
    }
}

/// Left-to-right order of the stages in a lineage picture.
fn stage_rank(stage: &str) -> usize {
    [
        "simulate", "ingest", "annotate", "cache", "train", "eval", "promote",
    ]
    .iter()
    .position(|s| *s == stage)
    .unwrap_or(7)
}

/// Where the nodes of a lineage picture go: every run and artifact in a column (left to
/// right from the logs to the target) and a row within it.
pub struct Placement {
    /// Column -> the run ids and artifacts in it, top to bottom.
    pub rows: BTreeMap<usize, Vec<String>>,
    /// Every artifact (table@version, model@id) with the run that wrote it, if any.
    pub artifacts: Vec<(String, Option<String>)>,
    pub columns: usize,
}

impl Lineage {
    /// A run sits at 2 x its stage's rank + 1, an artifact one column right of the run that
    /// wrote it (column 0 when it came from outside the pipeline).
    pub fn placement(&self) -> Placement {
        let mut col: BTreeMap<String, usize> = BTreeMap::new();
        for r in &self.runs {
            col.insert(r.run_id.clone(), 2 * stage_rank(&r.stage) + 1);
        }
        let mut arts: Vec<(String, Option<String>)> = self.nodes.clone();
        for r in &self.runs {
            for (k, v) in &r.outputs {
                let a = format!("{k}@{v}");
                if !arts.iter().any(|n| n.0 == a) {
                    arts.push((a, Some(r.run_id.clone())));
                }
            }
        }
        for (a, by) in &arts {
            let c = by.as_ref().and_then(|b| col.get(b)).map_or(0, |c| c + 1);
            col.insert(a.clone(), c);
        }
        let columns = col.values().max().map_or(1, |m| m + 1);
        let mut rows: BTreeMap<usize, Vec<String>> = BTreeMap::new();
        for r in &self.runs {
            rows.entry(col[&r.run_id])
                .or_default()
                .push(r.run_id.clone());
        }
        for (a, _) in &arts {
            rows.entry(col[a]).or_default().push(a.clone());
        }
        Placement {
            rows,
            artifacts: arts,
            columns,
        }
    }

    /// The graph as a PNG: artifacts (table@version, model@id) as rounded labels, runs as
    /// boxes, in columns from the logs on the left to the target on the right.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), crate::plot::PlotError> {
        use plotters::prelude::*;
        crate::plot::fonts();
        let Placement {
            rows,
            artifacts: arts,
            columns,
        } = self.placement();
        let tallest = rows.values().map(Vec::len).max().unwrap_or(1);
        let (cw, rh) = (190i32, 46i32);
        let (w, h) = (
            (columns as i32 * cw + 20) as u32,
            (tallest as i32 * rh + 40) as u32,
        );
        let mut pos: BTreeMap<String, (i32, i32)> = BTreeMap::new();
        for (c, names) in &rows {
            for (i, n) in names.iter().enumerate() {
                pos.insert(n.clone(), (*c as i32 * cw + 10, i as i32 * rh + 30));
            }
        }
        let mut buf = vec![255u8; (w * h * 3) as usize];
        let plot = crate::plot::PlotError::Plot;
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            let text = ("sans-serif", 12).into_font().color(&BLACK);
            let bw = cw - 30;
            let line = |from: &str, to: &str| -> Result<(), crate::plot::PlotError> {
                if let (Some(a), Some(b)) = (pos.get(from), pos.get(to)) {
                    root.draw(&PathElement::new(
                        vec![(a.0 + bw, a.1 + 14), (b.0, b.1 + 14)],
                        RGBColor(120, 120, 120),
                    ))
                    .map_err(|e| plot(e.to_string()))?;
                }
                Ok(())
            };
            for (a, r) in &self.edges {
                line(a, r)?;
            }
            for r in &self.runs {
                for (k, v) in &r.outputs {
                    line(&r.run_id, &format!("{k}@{v}"))?;
                }
            }
            for r in &self.runs {
                let (x, y) = pos[&r.run_id];
                root.draw(&Rectangle::new(
                    [(x, y), (x + bw, y + 28)],
                    RGBColor(200, 220, 245).filled(),
                ))
                .map_err(|e| plot(e.to_string()))?;
                root.draw(&Text::new(
                    format!("{} {}", r.stage, &r.key[..8]),
                    (x + 4, y + 8),
                    text.clone(),
                ))
                .map_err(|e| plot(e.to_string()))?;
            }
            for (a, by) in &arts {
                let (x, y) = pos[a];
                let fill = if by.is_some() {
                    RGBColor(235, 235, 235)
                } else {
                    RGBColor(250, 230, 200)
                };
                root.draw(&Rectangle::new(
                    [(x, y + 2), (x + bw, y + 26)],
                    fill.filled(),
                ))
                .map_err(|e| plot(e.to_string()))?;
                let label: String = a.chars().take(26).collect();
                root.draw(&Text::new(label, (x + 4, y + 8), text.clone()))
                    .map_err(|e| plot(e.to_string()))?;
            }
            root.draw(&Text::new(
                "boxes: stage runs (stage, key); grey: artifacts they wrote; orange: written outside a pipeline run",
                (10, 8),
                ("sans-serif", 12).into_font().color(&RGBColor(90, 90, 90)),
            ))
            .map_err(|e| plot(e.to_string()))?;
            root.present().map_err(|e| plot(e.to_string()))?;
        }
        crate::plot::save_rgb(path, w, h, buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A status reads back from the name the table stores, and `--json` prints that same name.
    #[test]
    fn run_statuses_are_stored_and_printed_by_name() {
        for s in [RunStatus::Ran, RunStatus::Skipped, RunStatus::Failed] {
            assert_eq!(RunStatus::from_name(s.name()), Some(s));
            assert_eq!(
                serde_json::to_value(s).ok(),
                Some(serde_json::json!(s.name()))
            );
        }
        assert_eq!(RunStatus::from_name("done"), None);
    }

    #[test]
    fn keys_are_injective_over_their_parts_and_ignore_key_order() {
        let p = serde_json::json!({ "a": 1, "b": { "y": 2, "x": [1, 2] } });
        let q = serde_json::json!({ "b": { "x": [1, 2], "y": 2 }, "a": 1 });
        let i = |v: &[(&str, &str)]| {
            v.iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect::<BTreeMap<_, _>>()
        };
        let k = stage_key("cache", &p, &i(&[("labels", "3")]));
        assert_eq!(
            k,
            stage_key("cache", &q, &i(&[("labels", "3")])),
            "parameter key order does not matter"
        );
        assert_ne!(
            k,
            stage_key("cache", &p, &i(&[("labels", "4")])),
            "an input version does"
        );
        assert_ne!(
            k,
            stage_key("train", &p, &i(&[("labels", "3")])),
            "so does the stage"
        );
        // Concatenation would make these two equal; the length prefixes keep them apart.
        assert_ne!(
            stage_key("s", &p, &i(&[("ab", "c")])),
            stage_key("s", &p, &i(&[("a", "bc")]))
        );
    }

    #[test]
    fn a_run_is_reusable_only_while_its_outputs_are_current() {
        let mut r = RunRecord::start("p", "cache", serde_json::json!({}), BTreeMap::new());
        r.outputs.insert("frames_2d".into(), "4".into());
        let all = vec![r.clone()];
        assert!(reusable(&all, "cache", &r.key, |_| Some("4".into())).is_some());
        assert!(
            reusable(&all, "cache", &r.key, |_| Some("5".into())).is_none(),
            "someone rewrote the output"
        );
        assert!(reusable(&all, "cache", "other", |_| Some("4".into())).is_none());
    }
}
