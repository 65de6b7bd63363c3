//! Curation queries (`sogm query`): polars SQL over every table of the warehouse.
//!
//! Each Delta table is registered under its name as a lazy scan of the Parquet files of one
//! version: the latest, or the one a pin (`labels@3`, or a dataset snapshot) names. The session
//! partition column, which Delta keeps in the log and the folder name rather than in the
//! files, is put back from the path, as `Warehouse::read_file` does. Only the tables and
//! columns a query names are read. The caller may add the model registry as the table `models`.

use super::{Table, Warehouse, WarehouseError};
use polars::prelude::*;
use polars::sql::SQLContext;
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Warehouse(#[from] WarehouseError),
    #[error("query: {0}")]
    Polars(String),
    #[error("{0}")]
    Usage(String),
}

impl From<PolarsError> for QueryError {
    fn from(e: PolarsError) -> Self {
        QueryError::Polars(e.to_string())
    }
}

/// A query's result and the table versions it read.
pub struct QueryResult {
    pub frame: DataFrame,
    /// Every registered table and the version it was read at.
    pub versions: BTreeMap<String, u64>,
}

/// Parses `table@version` pins.
pub fn parse_pins(pins: &[String]) -> Result<BTreeMap<Table, u64>, QueryError> {
    let mut out = BTreeMap::new();
    for p in pins {
        let bad = || {
            QueryError::Usage(format!(
                "--at {p:?}: expected TABLE@VERSION, e.g. labels@3 (tables: {})",
                Table::ALL.map(|t| t.name()).join(", ")
            ))
        };
        let (name, v) = p.split_once('@').ok_or_else(bad)?;
        let t = Table::from_name(name).ok_or_else(bad)?;
        out.insert(t, v.parse().map_err(|_| bad())?);
    }
    Ok(out)
}

/// The lazy scan of `table` at `version`, or None when it has no data files.
fn scan(
    wh: &Warehouse,
    table: Table,
    version: Option<u64>,
) -> Result<Option<LazyFrame>, QueryError> {
    let files = wh.files(table, version)?;
    if files.is_empty() {
        return Ok(None);
    }
    let dir = wh.table_dir(table);
    let path = |rel: &str| PlRefPath::new(dir.join(rel).to_string_lossy().into_owned());
    let parts = table.partition_columns();
    if parts.is_empty() {
        let paths: Vec<PlRefPath> = files.iter().map(|f| path(f)).collect();
        return Ok(Some(LazyFrame::scan_parquet_files(
            paths.into_iter().collect(),
            ScanArgsParquet::default(),
        )?));
    }
    // One scan per session folder (data/<session>/...), with the session put back as a column.
    let mut by_session: BTreeMap<&str, Vec<PlRefPath>> = BTreeMap::new();
    for f in &files {
        let session = super::session_of(f);
        by_session.entry(session).or_default().push(path(f));
    }
    let order: Vec<Expr> = table
        .schema()
        .fields()
        .iter()
        .map(|f| col(f.name().as_str()))
        .collect();
    let mut scans = Vec::with_capacity(by_session.len());
    for (session, paths) in by_session {
        let mut lf =
            LazyFrame::scan_parquet_files(paths.into_iter().collect(), ScanArgsParquet::default())?;
        for p in &parts {
            lf = lf.with_column(lit(session).alias(p.as_str()));
        }
        scans.push(lf.select(order.clone()));
    }
    Ok(Some(concat(scans, UnionArgs::default())?))
}

/// Runs `sql` with every table registered at its pinned (else latest) version.
/// `models`, when given, is registered as the table of that name (the model registry as
/// `eval::models::frame` lays it out: the warehouse stores model folders, it does not read
/// them).
pub fn query(
    wh: &Warehouse,
    sql: &str,
    pins: &BTreeMap<Table, u64>,
    models: Option<DataFrame>,
) -> Result<QueryResult, QueryError> {
    let mut ctx = SQLContext::new();
    let mut versions = BTreeMap::new();
    // Only the tables the statement names are opened and registered: a partitioned table is a
    // union of one scan per session, and building the one for lidar_points made a query on one
    // session's frames cost in proportion to the sessions stored (BENCHMARKS.md, "Scale").
    let words: std::collections::BTreeSet<String> = sql
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .filter(|w| !w.is_empty())
        .map(str::to_ascii_lowercase)
        .collect();
    for t in Table::ALL {
        if !words.contains(t.name()) && !pins.contains_key(&t) {
            continue;
        }
        let Some(latest) = wh.version(t)? else {
            if pins.contains_key(&t) {
                return Err(QueryError::Usage(format!(
                    "table {} does not exist in {}: nothing to pin",
                    t.name(),
                    wh.root().display()
                )));
            }
            continue;
        };
        let v = pins.get(&t).copied().unwrap_or(latest);
        if v > latest {
            return Err(QueryError::Usage(format!(
                "table {} has no version {v}: its latest is {latest}",
                t.name()
            )));
        }
        if let Some(lf) = scan(wh, t, Some(v))? {
            ctx.register(t.name(), lf);
            versions.insert(t.name().to_string(), v);
        }
    }
    // An error lists every table there is, registered for this statement or not.
    let mut names: Vec<String> = Table::ALL
        .iter()
        .filter(|t| wh.exists(**t))
        .map(|t| t.name().to_string())
        .collect();
    if let Some(m) = models {
        ctx.register("models", m.lazy());
        names.push("models".into());
    }
    let frame = ctx
        .execute(sql)
        .and_then(|lf| lf.collect())
        .map_err(|e| QueryError::Polars(format!("{e} (tables here: {})", names.join(", "))))?;
    Ok(QueryResult { frame, versions })
}

/// A cell as JSON: numbers, strings, booleans and nulls as themselves, anything else as text.
pub fn json_cell(v: &AnyValue<'_>) -> serde_json::Value {
    use serde_json::Value as J;
    match v {
        AnyValue::Null => J::Null,
        AnyValue::Boolean(b) => J::Bool(*b),
        AnyValue::String(s) => J::String(s.to_string()),
        AnyValue::StringOwned(s) => J::String(s.to_string()),
        AnyValue::Int8(x) => J::from(*x),
        AnyValue::Int16(x) => J::from(*x),
        AnyValue::Int32(x) => J::from(*x),
        AnyValue::Int64(x) => J::from(*x),
        AnyValue::UInt8(x) => J::from(*x),
        AnyValue::UInt16(x) => J::from(*x),
        AnyValue::UInt32(x) => J::from(*x),
        AnyValue::UInt64(x) => J::from(*x),
        AnyValue::Float32(x) => {
            serde_json::Number::from_f64(f64::from(*x)).map_or(J::Null, J::Number)
        }
        AnyValue::Float64(x) => serde_json::Number::from_f64(*x).map_or(J::Null, J::Number),
        other => J::String(other.to_string()),
    }
}

/// The rows of `df` as JSON objects, columns in order.
pub fn rows_json(df: &DataFrame) -> Result<Vec<serde_json::Value>, QueryError> {
    let cols = df.columns();
    let mut out = Vec::with_capacity(df.height());
    for i in 0..df.height() {
        let mut row = serde_json::Map::new();
        for c in cols {
            row.insert(c.name().to_string(), json_cell(&c.get(i)?));
        }
        out.push(serde_json::Value::Object(row));
    }
    Ok(out)
}
