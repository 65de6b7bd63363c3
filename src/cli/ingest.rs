//! `sogm ingest`, `sogm inspect`, `sogm sessions`, `sogm bench ingest`.

use super::{Ctx, Outcome, emit};
use crate::ingest::{self, IngestOptions, InputStatus};
use crate::warehouse::Warehouse;
use anyhow::Context;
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
    let failed = reports.iter().any(|r| r.status == InputStatus::Failed);
    let lossy = reports.iter().any(|r| r.status == InputStatus::Lossy);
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
        for r in reports.iter().filter(|r| r.status == InputStatus::Failed) {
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
    let rows = ingest::catalog::sessions(&wh)?;
    emit(ctx, &serde_json::to_value(&rows)?, || {
        ingest::catalog::table(&rows)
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
    let m = crate::bench::ingest::run(&crate::bench::ingest::IngestBenchOptions {
        file: a.file,
        duration_s: super::simulate::parse_duration(&a.duration)?,
    })?;
    emit(ctx, &m.json, || m.table.clone());
    Ok(Outcome::Ok)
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
    /// Also time annotating and caching one new session at the sizes up to this one (every
    /// session is annotated first, which at 10,000 takes hours).
    #[arg(long, default_value_t = 0)]
    annotate_up_to: usize,
    /// Run `sogm maintain` (no retention window) every this many sessions as the warehouse
    /// grows and before each size's timings, as a nightly upkeep would; 0: never, so the
    /// transaction log keeps every commit.
    #[arg(long, default_value_t = 1000)]
    maintain_every: usize,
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
        a.annotate_up_to,
        a.maintain_every,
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
    emit(ctx, &serde_json::to_value(&rows)?, || {
        crate::bench::scale::table(&rows)
    });
    Ok(Outcome::Ok)
}
