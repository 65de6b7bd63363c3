//! What an annotation run reports: the sessions added and failed, frames labelled and
//! relabelled, points changed per class, the permanent map's size, each session's SLAM summary
//! and the time per part; and its log lines.

use serde::Serialize;
use std::collections::BTreeMap;

/// What a run did, per class where it says so.
#[derive(Debug, Clone, Default, Serialize)]
pub struct AnnotateReport {
    pub run: i64,
    pub sessions: Vec<String>,
    pub mapping_session: Option<String>,
    pub added: Vec<String>,
    pub failed: Vec<FailedSession>,
    pub frames_labelled: u64,
    pub frames_relabelled: u64,
    pub points_changed: BTreeMap<String, u64>,
    pub permanent_points: u64,
    pub permanent_removed: u64,
    pub slam: Vec<SlamSummary>,
    pub warnings: Vec<String>,
    pub seconds: f64,
    /// Time spent per part, for the benchmark. `snapshot.<table>` entries are the loads of
    /// table snapshots, which fall inside the other parts (most in `prepare` and `load`).
    pub timings: BTreeMap<String, f64>,
    pub ray_checks: u64,
}

impl AnnotateReport {
    /// The run's summary as log lines: one per SLAM session, failure and warning, then totals.
    pub fn log_lines(&self) -> Vec<String> {
        let mut out: Vec<String> = self
            .slam
            .iter()
            .map(|s| {
                format!(
                    "slam: {} {} frames at {:.0} frames/s, {:.1} ICP iterations, {} untrusted, path {:.1} m, {} map points",
                    &s.session[..8.min(s.session.len())],
                    s.frames,
                    s.frames_per_s,
                    s.mean_iterations,
                    s.untrusted_frames,
                    s.path_length_m,
                    s.map_points
                )
            })
            .collect();
        out.extend(
            self.failed
                .iter()
                .map(|f| format!("annotate: session {} FAILED: {}", f.session, f.reason)),
        );
        out.extend(self.warnings.iter().map(|w| format!("warning: {w}")));
        out.push(format!(
            "annotate: run {}: {} sessions added, {} frames labelled, {} frames relabelled, points changed {:?}; permanent map {} points ({} removed) in {:.1} s",
            self.run,
            self.added.len(),
            self.frames_labelled,
            self.frames_relabelled,
            self.points_changed,
            self.permanent_points,
            self.permanent_removed,
            self.seconds
        ));
        out
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct FailedSession {
    pub session: String,
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct SlamSummary {
    pub session: String,
    pub frames: usize,
    pub frames_per_s: f64,
    pub mean_iterations: f64,
    pub untrusted_frames: usize,
    pub path_length_m: f64,
    pub map_points: usize,
}
