//! `sogm ingest`, `sogm inspect`, `sogm sessions`, `sogm bench ingest`.

use super::{Ctx, Outcome, emit};
use crate::ingest::{self, IngestOptions};
use crate::warehouse::{Table, Warehouse};
use anyhow::Context;
use arrow::array::{Array, Int64Array, StringArray};
use std::path::PathBuf;

/// Example: `sogm ingest logs/ --json`
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Log files or folders (walked for .mcap, .bag, .db3).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// The PointCloud2 topic to use as the lidar when a log has several.
    #[arg(long)]
    lidar_topic: Option<String>,
    /// Ingest only this worker's part of the inputs (I/N, e.g. a Kubernetes Indexed Job's
    /// completion index out of its completions): N workers with the same inputs, on one
    /// warehouse, ingest every log exactly once between them.
    #[arg(long)]
    shard: Option<crate::pipeline::Shard>,
}

pub(crate) fn run(ctx: &Ctx, a: Args) -> anyhow::Result<Outcome> {
    let mut files = ingest::collect_inputs(&a.inputs);
    if let Some(s) = a.shard {
        files.retain(|f| s.owns(f));
        eprintln!(
            "ingest: shard {}/{}: {} logs",
            s.index,
            s.count,
            files.len()
        );
    }
    for i in &a.inputs {
        if !i.exists() {
            anyhow::bail!("input {} does not exist", i.display());
        }
    }
    let wh = Warehouse::open(&ctx.warehouse)
        .with_context(|| format!("opening warehouse {}", ctx.warehouse.display()))?;
    let pb = super::bar(files.len() as u64, "ingest");
    let reports = ingest::ingest(
        &wh,
        &files,
        &IngestOptions {
            lidar_topic: a.lidar_topic,
        },
        &|| pb.inc(1),
    )?;
    pb.finish_and_clear();
    let failed = reports.iter().any(|r| r.status == "failed");
    let lossy = reports.iter().any(|r| r.status == "lossy");
    emit(ctx, &serde_json::json!({ "inputs": reports }), || {
        let mut s = String::from("status   frames    points  messages  path\n");
        for r in &reports {
            s.push_str(&format!(
                "{:<8} {:>6} {:>9} {:>9}  {}\n",
                r.status, r.lidar_frames, r.lidar_points, r.messages, r.path
            ));
            if let Some(e) = &r.error {
                s.push_str(&format!("         error: {e}\n"));
            }
            if let Some(n) = &r.note {
                for l in n.lines().take(5) {
                    s.push_str(&format!("         note: {l}\n"));
                }
            }
        }
        s
    });
    if failed {
        for r in reports.iter().filter(|r| r.status == "failed") {
            eprintln!("error: {}", r.error.as_deref().unwrap_or("failed"));
        }
        std::process::exit(1);
    }
    Ok(if lossy {
        Outcome::DataLoss
    } else {
        Outcome::Ok
    })
}

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    file: PathBuf,
    /// Also list every message (channel, sequence, log and publish time, data length).
    #[arg(long)]
    messages: bool,
}

pub(crate) fn inspect(ctx: &Ctx, a: InspectArgs) -> anyhow::Result<Outcome> {
    let i = ingest::inspect(&a.file, a.messages)?;
    let v = serde_json::to_value(&i)?;
    emit(ctx, &v, || {
        let mut s = format!(
            "{} ({}, profile {:?}): {} messages, status {}\n",
            i.path,
            i.format.name(),
            i.profile,
            i.messages,
            i.status
        );
        if let (Some(a), Some(b)) = (i.start_ns, i.end_ns) {
            s.push_str(&format!(
                "time range: {a} .. {b} ns ({:.3} s)\n",
                (b - a) as f64 * 1e-9
            ));
        }
        for t in &i.topics {
            s.push_str(&format!("{:>8}  {:<40} {}\n", t.count, t.topic, t.ty));
        }
        for e in &i.errors {
            s.push_str(&format!("error: {e}\n"));
        }
        s
    });
    Ok(if i.status == "clean" {
        Outcome::Ok
    } else {
        Outcome::DataLoss
    })
}

pub(crate) fn sessions(ctx: &Ctx) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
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
                rows.push(serde_json::json!({
                    "session_id": gs(&id), "source_path": gs(&path), "status": gs(&status), "format": gs(&fmt),
                    "messages": gn(&msgs), "lidar_frames": gn(&frames), "lidar_points": gn(&points),
                    "start_ns": start.as_ref().filter(|c| !c.is_null(i)).map(|c| c.value(i)),
                }));
            }
        }
    }
    // Stable order whatever the table's file order: by start time, as annotation takes them.
    rows.sort_by(|a, b| {
        let key = |r: &serde_json::Value| {
            (
                r["start_ns"].as_i64().unwrap_or(i64::MAX),
                r["session_id"].as_str().unwrap_or("").to_string(),
            )
        };
        key(a).cmp(&key(b))
    });
    let v = serde_json::Value::Array(rows.clone());
    emit(ctx, &v, || {
        let mut s = String::from("session_id        status  frames    points  path\n");
        for r in &rows {
            s.push_str(&format!(
                "{:.16}  {:<6} {:>6} {:>9}  {}\n",
                r["session_id"].as_str().unwrap_or(""),
                r["status"].as_str().unwrap_or(""),
                r["lidar_frames"],
                r["lidar_points"],
                r["source_path"].as_str().unwrap_or("")
            ));
        }
        s
    });
    Ok(Outcome::Ok)
}

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// An existing log to ingest; by default a two-minute simulated session is generated.
    #[arg(long)]
    file: Option<PathBuf>,
    #[arg(long, default_value = "120s")]
    duration: String,
}

pub(crate) fn bench(ctx: &Ctx, a: BenchArgs) -> anyhow::Result<Outcome> {
    let dir = std::env::temp_dir().join(format!("sogm-bench-ingest-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let file = match a.file {
        Some(f) => f,
        None => {
            let cfg = crate::sim::SimConfig {
                duration_s: super::simulate::parse_duration(&a.duration)?,
                ..Default::default()
            };
            let world = crate::sim::world::World::load(&cfg.world)?;
            let s = crate::sim::simulate(&cfg, &world, 0)?;
            let p = dir.join("bench.mcap");
            crate::sim::record::write_mcap(&s, &cfg, &p)?;
            p
        }
    };
    let bytes = std::fs::metadata(&file)?.len();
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
    let rss = peak_rss_kb();
    // Peers in the same run: the Python reference script, and `zstd -d` over the file's own
    // compressed chunks (the physical floor of reading it).
    let py = python_reference(&file, &dir);
    let floor = zstd_floor(&file, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    let v = serde_json::json!({
        "file_bytes": bytes, "seconds": secs, "mb_per_s": bytes as f64 / 1e6 / secs,
        "points": points, "points_per_s": points as f64 / secs, "peak_rss_kb": rss,
        "status": r.first().map(|r| r.status.clone()),
        "python_seconds": py, "python_ratio": py.map(|p| p / secs),
        "zstd_d_mb_per_s": floor, "fraction_of_zstd": floor.map(|f| bytes as f64 / 1e6 / secs / f),
    });
    emit(ctx, &v, || {
        format!(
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
        )
    });
    Ok(Outcome::Ok)
}

/// Peak resident set size of this process (Linux), in kB.
pub(crate) fn peak_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn python_reference(file: &std::path::Path, dir: &std::path::Path) -> Option<f64> {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/ingest_reference.py");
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
fn zstd_floor(file: &std::path::Path, dir: &std::path::Path) -> Option<f64> {
    let bytes = std::fs::read(file).ok()?;
    // Each zstd chunk's compressed records, concatenated: a valid multi-frame .zst.
    let mut frames = Vec::new();
    let summary = mcap::Summary::read(&bytes).ok()??;
    for ci in &summary.chunk_indexes {
        let start = (ci.chunk_start_offset + ci.chunk_length - ci.compressed_size) as usize;
        if ci.compression == "zstd" {
            frames.extend_from_slice(bytes.get(start..start + ci.compressed_size as usize)?);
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

/// Example: `sogm bench scale --sessions 10,100,1000 --duration 0.5s`
#[derive(clap::Args, Debug)]
pub struct ScaleArgs {
    /// Warehouse sizes to measure at, ascending (one warehouse grows through them).
    #[arg(long, value_delimiter = ',', default_value = "10,100,1000,10000")]
    sessions: Vec<usize>,
    /// Length of each simulated session.
    #[arg(long, default_value = "0.5s")]
    duration: String,
    /// Where the logs and the warehouse go (a temporary folder, removed after, by default).
    #[arg(long)]
    dir: Option<PathBuf>,
}

pub(crate) fn bench_scale(ctx: &Ctx, a: ScaleArgs) -> anyhow::Result<Outcome> {
    let keep = a.dir.is_some();
    let dir = a.dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("sogm-bench-scale-{}", std::process::id()))
    });
    std::fs::create_dir_all(&dir)?;
    let pb = super::bar(0, "scale");
    let rows = crate::bench::scale::run(
        &dir,
        &a.sessions,
        super::simulate::parse_duration(&a.duration)?,
        &|what, d, n| {
            pb.set_message(what.to_string());
            pb.set_length(n as u64);
            pb.set_position(d as u64);
        },
    );
    pb.finish_and_clear();
    if !keep {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let rows = rows?;
    let base = rows.first().cloned();
    emit(ctx, &serde_json::to_value(&rows)?, || {
        let mut s = String::from(
            "sessions  ingest one     read sessions  query one      open+versions  log files  checkpoints  data files  peak RSS\n",
        );
        for r in &rows {
            let ratio = |v: f64, b: f64| format!("{v:>7.3} s {:>4.1}x", v / b.max(1e-9));
            let b = base.as_ref().unwrap_or(r);
            s += &format!(
                "{:>8}  {}  {}  {}  {}  {:>9}  {:>11}  {:>10}  {:>6.0} MB\n",
                r.sessions,
                ratio(r.ingest_one_s, b.ingest_one_s),
                ratio(r.read_sessions_s, b.read_sessions_s),
                ratio(r.query_one_session_s, b.query_one_session_s),
                ratio(r.open_and_versions_s, b.open_and_versions_s),
                r.log_files,
                r.checkpoints,
                r.data_files,
                r.peak_rss_mb
            );
        }
        s + "(ratios against the first size)\n"
    });
    Ok(Outcome::Ok)
}
