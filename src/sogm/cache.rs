//! Building the 2D frame cache (`sogm cache`, reference-implementation.md section 2.1): one
//! warehouse table, `frames_2d`, holding every annotated session's frames flattened
//! (`frame_2d`). A frame is rebuilt only when the digest of its labels changed, so relabelling a
//! few frames of a session costs those frames. A session whose labels files are the ones its
//! cache was built from (their digest ends the cache file's attempt folder, `c<n>-<digest>`)
//! is not read at all, so updating the cache for one new session costs the same however many
//! sessions the warehouse holds.

use super::frame_2d::{Frame2d, flatten, ground_plane, labels_digest, read_frames_2d};
use super::{SogmConfig, SogmError};
use crate::warehouse::{Table, Warehouse, column};
use arrow::array::{ArrayRef, Float32Array, Int8Array, Int32Array, Int64Array, RecordBatch};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// Digest of each frame's labels, from the labels table (frames without points have no rows
/// there and no entry here).
fn frame_digests(wh: &Warehouse, session: &str) -> Result<BTreeMap<i32, i64>, SogmError> {
    let t = Table::Labels;
    let (mut frames, mut labels): (Vec<i32>, Vec<i8>) = (Vec::new(), Vec::new());
    for b in wh.read_session_columns(t, session, None, &["frame", "label"])? {
        frames.extend_from_slice(column::<Int32Array>(t, &b, "frame")?.values());
        labels.extend_from_slice(column::<Int8Array>(t, &b, "label")?.values());
    }
    Ok(crate::warehouse::runs(&frames)
        .map(|(f, rows)| (f, labels_digest(&labels[rows])))
        .collect())
}

/// The session's lidar frame indices, in order.
fn frame_list(wh: &Warehouse, session: &str) -> Result<Vec<i32>, SogmError> {
    let t = Table::LidarFrames;
    let mut out = Vec::new();
    for b in wh.read_session(t, session, None)? {
        out.extend(
            column::<Int32Array>(t, &b, "frame")?
                .values()
                .iter()
                .copied(),
        );
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// What `sogm cache` did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct CacheReport {
    pub sessions: usize,
    pub sessions_rewritten: usize,
    /// Sessions whose labels files are the ones their cache was built from: not read.
    pub sessions_unchanged: usize,
    /// Frames, points and bytes below are those of the sessions read (all but the unchanged).
    pub frames: usize,
    pub frames_rebuilt: usize,
    pub points_2d: u64,
    pub cache_bytes: u64,
    pub raw_points_bytes: u64,
    pub bytes_per_frame_2d: f64,
    pub bytes_per_frame_raw: f64,
    pub seconds: f64,
    /// Seconds of the table snapshots' loads (`snapshot.<table>`), inside `seconds`.
    pub timings: std::collections::BTreeMap<String, f64>,
}

impl CacheReport {
    /// The build's summary as one log line.
    pub fn log_line(&self) -> String {
        format!(
            "cache: {} sessions ({} rewritten, {} unchanged since their labels), {} frames read ({} rebuilt), {} 2D points, {:.0} bytes/frame against {:.0} for the raw points, {:.1} s",
            self.sessions,
            self.sessions_rewritten,
            self.sessions_unchanged,
            self.frames,
            self.frames_rebuilt,
            self.points_2d,
            self.bytes_per_frame_2d,
            self.bytes_per_frame_raw,
            self.seconds
        )
    }
}

/// Builds or updates the 2D cache of every annotated session.
pub fn build_cache(
    wh: &Warehouse,
    cfg: &SogmConfig,
    progress: &(dyn Fn(&str, u64, u64) + Sync),
) -> Result<CacheReport, SogmError> {
    let started = std::time::Instant::now();
    let (run, sessions) = crate::annotate::last_run_sessions(wh)?;
    let mut rep = CacheReport {
        sessions: sessions.len(),
        ..Default::default()
    };
    // Each table's files listed once (a listing per session would grow with the sessions).
    let labels = wh.files_by_session(Table::Labels)?;
    let cached = wh.files_by_session(Table::Frames2d)?;
    let none = Vec::new();
    // Two sessions at a time on two cores: reading and writing Parquet is single-threaded.
    let done = std::sync::atomic::AtomicU64::new(0);
    let per: Vec<SessionCache> = sessions
        .par_iter()
        .with_max_len(1)
        .map(|s| {
            let sig = labels_sig(labels.get(s).unwrap_or(&none));
            let old = cached.get(s).unwrap_or(&none);
            let suffix = format!("-{sig}");
            let current = !old.is_empty()
                && old
                    .iter()
                    .all(|f| crate::warehouse::attempt_of(f).ends_with(&suffix));
            let c = if current {
                Ok(SessionCache {
                    unchanged: true,
                    ..SessionCache::default()
                })
            } else {
                cache_session(wh, s, cfg, run, &sig, old)
            };
            let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress("cache", k, sessions.len() as u64);
            c
        })
        .collect::<Result<_, _>>()?;
    let (mut adds, mut removes) = (Vec::new(), Vec::new());
    let mut read = std::collections::HashSet::new();
    for (c, s) in per.into_iter().zip(&sessions) {
        if c.unchanged {
            rep.sessions_unchanged += 1;
            continue;
        }
        read.insert(s.as_str());
        rep.frames += c.frames;
        rep.frames_rebuilt += c.rebuilt;
        rep.points_2d += c.points_2d;
        if let Some((add, remove)) = c.staged {
            adds.push(add);
            removes.extend(remove);
            rep.sessions_rewritten += 1;
        }
    }
    if !adds.is_empty() {
        wh.commit(Table::Frames2d, &adds, &removes)?;
    }
    // A night's update reads a session or two: their files are listed one by one, without
    // loading the raw points' snapshot (a row per session) for this one figure; past a few,
    // the table is listed once.
    let size = |t: Table| -> Result<u64, SogmError> {
        let files: Vec<String> = if read.len() <= 4 {
            let mut v = Vec::new();
            for s in &read {
                v.extend(wh.session_files(t, s, None)?);
            }
            v
        } else {
            wh.files(t, None)?
                .into_iter()
                .filter(|p| read.contains(crate::warehouse::session_of(p)))
                .collect()
        };
        Ok(files.iter().map(|p| wh.file_size(t, p)).sum())
    };
    rep.cache_bytes = size(Table::Frames2d)?;
    rep.raw_points_bytes = size(Table::LidarPoints)?;
    rep.bytes_per_frame_2d = rep.cache_bytes as f64 / rep.frames.max(1) as f64;
    rep.bytes_per_frame_raw = rep.raw_points_bytes as f64 / rep.frames.max(1) as f64;
    rep.seconds = started.elapsed().as_secs_f64();
    for (table, s) in wh.load_seconds() {
        rep.timings.insert(format!("snapshot.{table}"), s);
    }
    progress("cache", sessions.len() as u64, sessions.len() as u64);
    Ok(rep)
}

/// What caching one session did: its frames and 2D points, how many frames were rebuilt, and
/// the file staged to replace its old ones (None when nothing changed); `unchanged` when it
/// was not read at all.
#[derive(Default)]
struct SessionCache {
    frames: usize,
    rebuilt: usize,
    points_2d: u64,
    staged: Option<(crate::warehouse::Staged, Vec<String>)>,
    unchanged: bool,
}

/// What a session's cache is built from, as the suffix of its attempt folder: a digest of its
/// `labels` files' paths (each labelling writes new files; the paths name the attempt).
fn labels_sig(files: &[String]) -> String {
    let mut sorted: Vec<&String> = files.iter().collect();
    sorted.sort();
    let mut h = blake3::Hasher::new();
    for f in sorted {
        h.update(&(f.len() as u64).to_le_bytes());
        h.update(f.as_bytes());
    }
    h.finalize().to_hex()[..12].to_string()
}

/// Brings one session's 2D cache up to date with its labels (`sig`, their files' digest;
/// `files`, its cache files now): stages its new `frames_2d` file, in an attempt folder named
/// by `sig`.
fn cache_session(
    wh: &Warehouse,
    s: &str,
    cfg: &SogmConfig,
    run: i64,
    sig: &str,
    files: &[String],
) -> Result<SessionCache, SogmError> {
    let old: BTreeMap<i32, Frame2d> = read_frames_2d(wh, s)?
        .into_iter()
        .map(|f| (f.frame, f))
        .collect();
    let points = |frames: &mut dyn Iterator<Item = &Frame2d>| -> u64 {
        frames.map(|f| f.xy.len() as u64).sum()
    };
    // The labels alone say whether anything changed: only then are the points loaded.
    let digests = frame_digests(wh, s)?;
    // The same labels under new files (a cache written before attempts were named by their
    // labels): the rows stay, rewritten once under the name that lets later runs skip them.
    if digests.len() == old.len()
        && digests
            .iter()
            .all(|(f, d)| old.get(f).is_some_and(|o| o.digest == *d))
    {
        let built: Vec<Frame2d> = old.into_values().collect();
        let mut out = SessionCache {
            frames: built.len(),
            points_2d: points(&mut built.iter()),
            ..SessionCache::default()
        };
        out.staged = Some(stage(wh, s, &built, run, sig, files)?);
        return Ok(out);
    }
    // Only the frames whose labels changed (or that are not cached yet) are loaded and
    // flattened again: on a night that relabels a few frames per session, that is a few row
    // groups of each instead of every point.
    let listed = frame_list(wh, s)?;
    let stale: BTreeSet<i32> = listed
        .iter()
        .copied()
        .filter(|f| match (old.get(f), digests.get(f)) {
            (Some(o), Some(d)) => o.digest != *d,
            // A frame without points has no labels: as cached.
            (Some(_), None) => false,
            (None, _) => true,
        })
        .collect();
    let only = (!old.is_empty()).then_some(&stale);
    // Without a cache yet every frame is stale, and all of them are read.
    let fresh = crate::session::labelled_frames_of(wh, s, only, false)?;
    let plane = ground_plane(wh, s, cfg)?;
    let mut flat: BTreeMap<i32, Frame2d> = fresh
        .par_iter()
        .map(|f| (f.frame, flatten(f, plane, cfg)))
        .collect();
    drop(fresh);
    let rebuilt = flat.len();
    let built: Vec<Frame2d> = listed
        .iter()
        .filter_map(|f| flat.remove(f).or_else(|| old.get(f).cloned()))
        .collect();
    Ok(SessionCache {
        frames: built.len(),
        rebuilt,
        points_2d: points(&mut built.iter()),
        staged: Some(stage(wh, s, &built, run, sig, files)?),
        unchanged: false,
    })
}

/// Stages a session's cache file in a new attempt folder `c<n>-<sig>`; with the files it
/// replaces.
fn stage(
    wh: &Warehouse,
    s: &str,
    built: &[Frame2d],
    run: i64,
    sig: &str,
    files: &[String],
) -> Result<(crate::warehouse::Staged, Vec<String>), SogmError> {
    let batches = frames_2d_batches(s, built, run)?;
    let attempt = format!("c{}-{sig}", wh.attempts(Table::Frames2d, s)?.len());
    let add = wh.stage(Table::Frames2d, s, &attempt, 0, &mut batches.into_iter())?;
    Ok((add, files.to_vec()))
}

/// The `frames_2d` rows of `frames`, ten frames a batch. A batch that does not form (a frame
/// with more points than labels) fails the session: dropping it would commit a cache with
/// frames missing.
fn frames_2d_batches(
    session: &str,
    frames: &[Frame2d],
    run: i64,
) -> Result<Vec<RecordBatch>, SogmError> {
    let mut out = Vec::new();
    for chunk in frames.chunks(10) {
        let (mut f, mut st, mut x, mut y, mut l, mut d) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for fr in chunk {
            let n = fr.xy.len().max(1);
            f.extend(std::iter::repeat_n(fr.frame, n));
            st.extend(std::iter::repeat_n(fr.stamp_ns, n));
            d.extend(std::iter::repeat_n(fr.digest, n));
            if fr.xy.is_empty() {
                x.push(f32::NAN);
                y.push(f32::NAN);
                l.push(0);
            }
            x.extend(fr.xy.iter().map(|p| p[0]));
            y.extend(fr.xy.iter().map(|p| p[1]));
            l.extend(fr.label.iter().copied());
        }
        let n = f.len();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int32Array::from(f)),
            Arc::new(Int64Array::from(st)),
            Arc::new(Float32Array::from(x)),
            Arc::new(Float32Array::from(y)),
            Arc::new(Int8Array::from(l)),
            Arc::new(Int64Array::from(d)),
            Arc::new(Int64Array::from(vec![run; n])),
        ];
        let b = RecordBatch::try_new(Table::Frames2d.file_schema(), cols).map_err(|e| {
            SogmError::Session {
                session: session.to_string(),
                msg: format!(
                    "frames {}..{} of the 2D cache: {e}",
                    chunk.first().map_or(0, |f| f.frame),
                    chunk.last().map_or(0, |f| f.frame)
                ),
            }
        })?;
        out.push(b);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::label::DYNAMIC;

    #[test]
    fn a_cache_batch_that_does_not_form_fails_the_session_instead_of_vanishing() {
        let frame = |i: i32, n: usize, labels: usize| Frame2d {
            frame: i,
            stamp_ns: i64::from(i) * 100_000_000,
            xy: vec![[0.0, 0.0]; n],
            label: vec![DYNAMIC; labels],
            digest: 0,
        };
        let good: Vec<Frame2d> = (0..12).map(|i| frame(i, 3, 3)).collect();
        let b = frames_2d_batches("s", &good, 1).expect("rows");
        assert_eq!(b.iter().map(RecordBatch::num_rows).sum::<usize>(), 36);
        let mut bad = good;
        bad[11] = frame(11, 3, 2);
        let err = frames_2d_batches("s", &bad, 1).expect_err("a short label column");
        assert!(err.to_string().contains("frames 10..11"), "{err}");
    }
}
