//! `sogm bench annotate`: annotates N simulated sessions, then adds one more, then annotates
//! that one alone in a fresh warehouse: SLAM frames/s, ray-tracing checks/s and the cost of the
//! incremental step against the session on its own.

use super::sim::Sessions;
use super::{BenchError, Measured, Progress};
use crate::annotate::{self, AnnotateConfig, AnnotateReport};
use crate::ingest::{self, IngestOptions};
use crate::slam::SlamConfig;
use crate::warehouse::Warehouse;

pub fn run(a: &Sessions, progress: Progress) -> Result<Measured, BenchError> {
    let dir = super::scratch("annotate");
    let _ = std::fs::remove_dir_all(&dir);
    let mut files = a.simulate(&dir, progress)?;
    let last = files
        .pop()
        .ok_or_else(|| BenchError::Failed("the simulator wrote no session".into()))?;
    let (slam, ann) = (SlamConfig::default(), AnnotateConfig::default());
    let quiet = |_: &str, _: u64, _: u64| {};
    let wh = Warehouse::open(&dir.join("wh"))?;
    ingest::ingest(&wh, &files, &IngestOptions::default(), &|| {})?;
    eprintln!("annotating {} sessions ...", files.len());
    let base = annotate::annotate(&wh, &slam, &ann, &quiet)?;
    ingest::ingest(
        &wh,
        std::slice::from_ref(&last),
        &IngestOptions::default(),
        &|| {},
    )?;
    eprintln!("adding one ...");
    let add = annotate::annotate(&wh, &slam, &ann, &quiet)?;
    let alone_wh = Warehouse::open(&dir.join("alone"))?;
    ingest::ingest(
        &alone_wh,
        std::slice::from_ref(&last),
        &IngestOptions::default(),
        &|| {},
    )?;
    eprintln!("annotating it alone ...");
    let alone = annotate::annotate(&alone_wh, &slam, &ann, &quiet)?;
    drop((wh, alone_wh));
    let _ = std::fs::remove_dir_all(&dir);
    let t = |r: &AnnotateReport, k: &str| r.timings.get(k).copied().unwrap_or(0.0);
    let frames: usize = base.slam.iter().map(|s| s.frames).sum();
    let slam_fps = frames as f64 / t(&base, "slam").max(1e-9);
    let checks_per_s = base.ray_checks as f64 / t(&base, "raytrace").max(1e-9);
    let threads = rayon::current_num_threads();
    let json = serde_json::json!({
        "sessions": a.sessions,
        "frames": frames,
        "slam_frames_per_s": slam_fps,
        "ray_checks_per_s": checks_per_s,
        "annotate_n_s": base.seconds,
        "add_one_s": add.seconds,
        "one_alone_s": alone.seconds,
        "add_over_alone": add.seconds / alone.seconds.max(1e-9),
        "add_frames_relabelled": add.frames_relabelled,
        "add_points_changed": add.points_changed,
        "timings_n": base.timings,
        "timings_add": add.timings,
        "threads": threads,
    });
    let mut s = String::from("| what | value |\n|---|---|\n");
    s += &format!(
        "| sessions annotated first | {} ({} frames, {} s each) |\n",
        a.sessions, frames, a.duration
    );
    s += &format!("| SLAM frames/s (32 x 1024 lidar, {threads} threads) | {slam_fps:.1} |\n");
    s += &format!("| ray tracing map-point checks/s | {checks_per_s:.3e} |\n");
    s += &format!(
        "| annotate {} sessions, one run | {:.1} s |\n",
        a.sessions, base.seconds
    );
    s += &format!(
        "| add session {} (relabels {} frames of earlier sessions) | {:.1} s |\n",
        a.sessions + 1,
        add.frames_relabelled,
        add.seconds
    );
    s += &format!("| annotate that session alone | {:.1} s |\n", alone.seconds);
    s += &format!(
        "| add / alone | {:.2} |\n",
        add.seconds / alone.seconds.max(1e-9)
    );
    Ok(Measured { json, table: s })
}
