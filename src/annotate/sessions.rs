//! Which sessions there are to annotate (those with lidar frames, by start time) and which are
//! annotated (those the last committed annotation run lists).

use super::{AnnotateError, tables};
use crate::warehouse::{Table, Warehouse};

/// Sessions of the warehouse with lidar frames, by start time.
pub(crate) fn lidar_sessions(wh: &Warehouse) -> Result<Vec<String>, AnnotateError> {
    use crate::warehouse::column;
    use arrow::array::{Int64Array, StringArray};
    let mut v: Vec<(i64, String)> = Vec::new();
    if wh.version(Table::Sessions)?.is_none() {
        return Ok(vec![]);
    }
    let t = Table::Sessions;
    let cols = ["session_id", "start_ns", "lidar_frames"];
    // Three of its 19 columns: the source paths, topic counts and notes are most of its bytes.
    let mut batches = Vec::new();
    for rel in wh.files(t, None)? {
        batches.extend(wh.read_file_columns(t, &rel, &cols, None)?);
    }
    for b in batches {
        let (id, start, frames) = (
            column::<StringArray>(t, &b, "session_id")?,
            column::<Int64Array>(t, &b, "start_ns")?,
            column::<Int64Array>(t, &b, "lidar_frames")?,
        );
        for i in 0..b.num_rows() {
            if frames.value(i) > 0 {
                v.push((start.value(i), id.value(i).to_string()));
            }
        }
    }
    v.sort();
    Ok(v.into_iter().map(|x| x.1).collect())
}

/// Sessions the last committed annotation run lists, in annotation order.
pub fn annotated_sessions(wh: &Warehouse) -> Result<Vec<String>, AnnotateError> {
    Ok(tables::last_run(wh)?
        .map(|r| r.sessions)
        .unwrap_or_default())
}

/// An annotated session by id prefix, or by default the first (`last == false`) or the last.
pub fn annotated_session(
    wh: &Warehouse,
    prefix: Option<&str>,
    last: bool,
) -> Result<String, AnnotateError> {
    let sessions = annotated_sessions(wh)?;
    match prefix {
        Some(p) => sessions
            .iter()
            .find(|s| s.starts_with(p))
            .cloned()
            .ok_or_else(|| {
                AnnotateError::Usage(format!(
                    "no annotated session starts with {p:?} (see `sogm sessions`)"
                ))
            }),
        None => if last {
            sessions.last()
        } else {
            sessions.first()
        }
        .cloned()
        .ok_or_else(|| {
            AnnotateError::Usage(format!(
                "no annotated session in {}: run `sogm annotate` and `sogm cache` first",
                wh.root().display()
            ))
        }),
    }
}

/// Number of the last committed annotation run (0 when none) and the sessions it lists, from
/// one read of its row.
pub fn last_run_sessions(wh: &Warehouse) -> Result<(i64, Vec<String>), AnnotateError> {
    Ok(tables::last_run(wh)?
        .map(|r| (r.run, r.sessions))
        .unwrap_or_default())
}
