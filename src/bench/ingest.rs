//! `sogm bench ingest`: the ingest of one log (a simulated two-minute session by default), MB/s
//! and points/s with the peak RSS, against two peers in the same run: the Python reference
//! script, and `zstd -d` over the file's own compressed chunks (the physical floor of reading
//! it).

use super::{BenchError, Measured};
use crate::ingest::{self, IngestOptions};
use crate::warehouse::Warehouse;
use std::path::{Path, PathBuf};

pub struct IngestBenchOptions {
    /// An existing log to ingest; None simulates a session of `duration_s`.
    pub file: Option<PathBuf>,
    pub duration_s: f64,
}

pub fn run(o: &IngestBenchOptions) -> Result<Measured, BenchError> {
    let dir = super::scratch("ingest");
    std::fs::create_dir_all(&dir).map_err(super::io(&dir))?;
    let file = match &o.file {
        Some(f) => f.clone(),
        None => {
            let cfg = crate::sim::SimConfig {
                duration_s: o.duration_s,
                ..Default::default()
            };
            let world = crate::sim::world::World::load(&cfg.world)?;
            let s = crate::sim::simulate(&cfg, &world, 0)?;
            let p = dir.join("bench.mcap");
            crate::sim::record::write_mcap(&s, &cfg, &p)?;
            p
        }
    };
    let bytes = std::fs::metadata(&file).map_err(super::io(&file))?.len();
    let wh = Warehouse::open(&dir.join("warehouse"))?;
    let t = std::time::Instant::now();
    let r = ingest::ingest(
        &wh,
        std::slice::from_ref(&file),
        &IngestOptions::default(),
        &|| {},
    )?;
    let secs = t.elapsed().as_secs_f64();
    let points = r.first().map(|r| r.lidar_points).unwrap_or(0);
    let rss = super::peak_rss_kb();
    let py = python_reference(&file, &dir);
    let floor = zstd_floor(&file, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    let json = serde_json::json!({
        "file_bytes": bytes, "seconds": secs, "mb_per_s": bytes as f64 / 1e6 / secs,
        "points": points, "points_per_s": points as f64 / secs, "peak_rss_kb": rss,
        "status": r.first().map(|r| r.status.clone()),
        "python_seconds": py, "python_ratio": py.map(|p| p / secs),
        "zstd_d_mb_per_s": floor, "fraction_of_zstd": floor.map(|f| bytes as f64 / 1e6 / secs / f),
    });
    let table = format!(
        "| what | value |\n|---|---|\n| file | {:.1} MB |\n| sogm ingest | {:.2} s, {:.1} MB/s, {:.2e} points/s |\n| peak RSS | {} MB |\n| python reference | {} |\n| zstd -d floor | {} |",
        bytes as f64 / 1e6,
        secs,
        bytes as f64 / 1e6 / secs,
        points as f64 / secs,
        rss / 1024,
        py.map(|p| format!("{p:.2} s (sogm {:.1}x faster)", p / secs))
            .unwrap_or_else(|| {
                "not run (python3 with mcap, mcap-ros2-support, pyarrow needed)".into()
            }),
        floor
            .map(|f| format!(
                "{f:.1} MB/s (sogm at {:.0}% of it)",
                100.0 * bytes as f64 / 1e6 / secs / f
            ))
            .unwrap_or_else(|| "zstd not installed".into()),
    );
    Ok(Measured { json, table })
}

/// Seconds the Python reference script takes over `file`; None (the reason on stderr) when
/// python3 or its packages are missing or the script fails.
fn python_reference(file: &Path, dir: &Path) -> Option<f64> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/ingest_reference.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(file)
        .arg(dir.join("ref.parquet"))
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "python reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
        return None;
    }
    serde_json::from_slice::<serde_json::Value>(&out.stdout).ok()?["seconds"].as_f64()
}

/// MB/s (of the MCAP file) at which `zstd -d` decompresses the file's chunks.
fn zstd_floor(file: &Path, dir: &Path) -> Option<f64> {
    let bytes = std::fs::read(file).ok()?;
    // Each zstd chunk's compressed records, concatenated: a valid multi-frame .zst.
    let mut frames = Vec::new();
    let summary = mcap::Summary::read(&bytes).ok()??;
    for ci in &summary.chunk_indexes {
        if ci.compression == "zstd" {
            // The records end the chunk; a damaged index gives up instead of underflowing.
            let end = ci.chunk_start_offset.checked_add(ci.chunk_length)?;
            let start = end.checked_sub(ci.compressed_size)?;
            frames.extend_from_slice(bytes.get(start as usize..end as usize)?);
        }
    }
    let zst = dir.join("chunks.zst");
    std::fs::write(&zst, &frames).ok()?;
    let t = std::time::Instant::now();
    let ok = std::process::Command::new("zstd")
        .args(["-d", "-q", "-c", "-T1"])
        .arg(&zst)
        .stdout(std::process::Stdio::null())
        .status()
        .ok()?;
    let secs = t.elapsed().as_secs_f64();
    ok.success().then(|| bytes.len() as f64 / 1e6 / secs)
}
