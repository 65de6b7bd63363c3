//! The ingest stage: logs (MCAP, ROS 1 bag, ROS 2 db3) into the warehouse's session tables
//! (`ingest::ingest`), keyed by the logs' digest. A log that could not be read whole is a
//! warning of the run, not a failure: the rest are ingested.

use crate::ingest::{IngestOptions, InputReport, InputStatus};
use crate::pipeline::lineage;
use crate::pipeline::runner::{Done, Observer, RunError, Runner, StageId};
use crate::warehouse::{Table, Warehouse};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// What the stage is keyed and replayed by.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Params {
    /// The lidar topic (None: the log's PointCloud2, else its LaserScan).
    pub lidar_topic: Option<String>,
}

/// The stage's work on `wh`, with no key or record: what `run` records and `sogm rerun` replays.
pub fn body(
    wh: &Warehouse,
    params: &Params,
    files: &[PathBuf],
    obs: &dyn Observer,
) -> Result<Vec<InputReport>, RunError> {
    let n = files.len() as u64;
    let count = std::sync::atomic::AtomicU64::new(0);
    let opts = IngestOptions {
        lidar_topic: params.lidar_topic.clone(),
    };
    let reports = crate::ingest::ingest(wh, files, &opts, &|| {
        let d = count.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        obs.progress("ingest", d, n)
    })?;
    for f in &reports {
        obs.log(&format!(
            "ingest: {:<8} {:>6} frames {:>9} points  {}",
            f.status, f.lidar_frames, f.lidar_points, f.path
        ));
    }
    Ok(reports)
}

/// Ingests `files`: the per-file reports when the stage ran (None when skipped).
pub fn run(r: &mut Runner<'_>, files: &[PathBuf]) -> Result<Option<Vec<InputReport>>, RunError> {
    r.set_logs(files.to_vec());
    let ingest_in = BTreeMap::from([("logs".to_string(), r.logs_digest()?)]);
    let (wh, obs) = (r.wh, r.obs);
    let params = Params::default();
    let done = r.stage(
        StageId::Ingest,
        serde_json::to_value(&params)?,
        ingest_in,
        |rec| {
            let reports = body(wh, &params, files, obs)?;
            for f in reports.iter().filter(|f| lost(f)) {
                rec.warnings.push(format!(
                    "{}: {} {}",
                    f.path,
                    f.status,
                    f.error.clone().unwrap_or_default()
                ));
            }
            rec.outputs = lineage::versions(wh, &Table::INGEST)?;
            Ok(reports)
        },
    )?;
    Ok(match done {
        Done::Ran(reports) => Some(reports),
        Done::Skipped(_) => None,
    })
}

/// Whether a file's ingest lost data (anything but a clean read or an already-stored log).
pub fn lost(f: &InputReport) -> bool {
    !matches!(f.status, InputStatus::Clean | InputStatus::Skipped)
}
