//! The lidar stream of a session: frames buffered until their truth arrives, and the writer
//! thread that encodes them into staged lidar_points files a row group at a time.

use crate::ingest::pointcloud::Cloud;
use crate::ingest::tables;
use crate::warehouse::{Staged, Table, Warehouse};
use arrow::array::RecordBatch;
use std::collections::{HashMap, VecDeque};
use std::sync::mpsc::Receiver;

/// Frames per staged lidar_points file, and per row group within it.
const FRAMES_PER_FILE: usize = 100;
pub(super) const FRAMES_PER_GROUP: usize = 10;
pub(super) const GROUPS_PER_FILE: usize = FRAMES_PER_FILE / FRAMES_PER_GROUP;

pub(super) struct Frame {
    pub(super) cloud: Cloud,
    pub(super) log_time: i64,
    pub(super) truth: Option<(Vec<i8>, Vec<i32>)>,
}

pub(super) struct LidarStream {
    pub(super) frames: tables::Frames,
    pub(super) pending: VecDeque<Frame>,
    pub(super) ready: Vec<Frame>,
    /// The file being written: its part number and the row groups sent to it.
    pub(super) file: Option<(usize, usize)>,
    pub(super) staged: Vec<Staged>,
    pub(super) points: i64,
    pub(super) dropped: i64,
}

/// One row group of a lidar_points file for the writer thread: Parquet encoding and
/// compression are half of an ingest's work, so they run on the second core while the reader
/// decodes the next frames.
pub(super) struct WriteJob {
    pub(super) topic: String,
    /// The file (part number) the group belongs to.
    pub(super) part: usize,
    /// Frame index of the group's first frame.
    pub(super) first: i32,
    pub(super) frames: Vec<Frame>,
    /// The file's last group: close it.
    pub(super) last: bool,
}

pub(super) type Written = Vec<(String, Result<Staged, crate::warehouse::WarehouseError>)>;

/// The writer thread: writes each group into its file as it arrives; what it staged (or the
/// first error) per topic comes back when the reader hangs up. Files left open then (a read
/// that failed) are removed.
pub(super) fn write_lidar(
    wh: &Warehouse,
    session: &str,
    attempt: &str,
    jobs: Receiver<WriteJob>,
) -> Written {
    let mut out = Vec::new();
    let mut open: HashMap<usize, crate::warehouse::StageWriter<'_>> = HashMap::new();
    let mut failed = false;
    for job in jobs {
        // After a failure the files are discarded anyway: keep draining so the reader never
        // blocks on a send.
        if failed {
            continue;
        }
        let r = (|| {
            let w = match open.entry(job.part) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert(wh.open_stage(Table::LidarPoints, session, attempt, job.part)?)
                }
            };
            w.write_group(frame_batches(job.frames, job.first))?;
            match job.last {
                true => open.remove(&job.part).map(|w| w.finish()).transpose(),
                false => Ok(None),
            }
        })();
        match r {
            Ok(Some(staged)) => out.push((job.topic, Ok(staged))),
            Ok(None) => {}
            Err(e) => {
                failed = true;
                out.push((job.topic, Err(e)));
            }
        }
    }
    out
}

/// One batch per frame of a row group starting at frame index `first`: the Parquet writer
/// encodes each as it comes, so no frame is copied into a row-group-sized array first.
fn frame_batches(frames: Vec<Frame>, first: i32) -> Vec<RecordBatch> {
    frames
        .into_iter()
        .enumerate()
        .map(|(k, f)| {
            tables::FramePoints {
                frame: first + k as i32,
                cloud: f.cloud,
                truth: f.truth,
            }
            .batch()
        })
        .collect()
}
