//! The catalogue of ingested sessions (`sogm sessions`): one entry per row of the `sessions`
//! table, in the order annotation takes them.

use crate::warehouse::{Table, Warehouse, WarehouseError};
use arrow::array::{Array, Int64Array, StringArray};
use serde::Serialize;

/// One session as the catalogue lists it.
#[derive(Debug, Clone, Serialize)]
pub struct Entry {
    pub session_id: String,
    pub source_path: String,
    pub status: String,
    pub format: String,
    pub messages: i64,
    pub lidar_frames: i64,
    pub lidar_points: i64,
    pub start_ns: Option<i64>,
}

/// Every session of the warehouse, by start time (then id).
pub fn sessions(wh: &Warehouse) -> Result<Vec<Entry>, WarehouseError> {
    let mut rows = Vec::new();
    if wh.version(Table::Sessions)?.is_some() {
        for b in wh.read(Table::Sessions, None)? {
            let s = |name: &str| {
                b.column_by_name(name)
                    .and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned())
            };
            let n = |name: &str| {
                b.column_by_name(name)
                    .and_then(|c| c.as_any().downcast_ref::<Int64Array>().cloned())
            };
            let (id, path, status, fmt) =
                (s("session_id"), s("source_path"), s("status"), s("format"));
            let (frames, points, msgs) = (n("lidar_frames"), n("lidar_points"), n("messages"));
            let start = n("start_ns");
            for i in 0..b.num_rows() {
                let gs = |c: &Option<StringArray>| {
                    c.as_ref()
                        .map(|c| c.value(i).to_string())
                        .unwrap_or_default()
                };
                let gn = |c: &Option<Int64Array>| c.as_ref().map(|c| c.value(i)).unwrap_or(0);
                rows.push(Entry {
                    session_id: gs(&id),
                    source_path: gs(&path),
                    status: gs(&status),
                    format: gs(&fmt),
                    messages: gn(&msgs),
                    lidar_frames: gn(&frames),
                    lidar_points: gn(&points),
                    start_ns: start.as_ref().filter(|c| !c.is_null(i)).map(|c| c.value(i)),
                });
            }
        }
    }
    // Stable order whatever the table's file order: by start time, as annotation takes them.
    rows.sort_by(|a, b| {
        let key = |r: &Entry| (r.start_ns.unwrap_or(i64::MAX), r.session_id.clone());
        key(a).cmp(&key(b))
    });
    Ok(rows)
}

/// The catalogue as a text table.
pub fn table(entries: &[Entry]) -> String {
    let mut s = String::from("session_id        status  frames    points  path\n");
    for r in entries {
        s.push_str(&format!(
            // The counts unpadded, as this listing printed them when they were JSON values
            // (whose Display ignores the width).
            "{:.16}  {:<6} {} {}  {}\n",
            r.session_id, r.status, r.lidar_frames, r.lidar_points, r.source_path
        ));
    }
    s
}
