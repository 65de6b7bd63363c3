//! Command-line front end: parses flags, calls the library, renders results.
//!
//! Every command takes `--json` and then prints exactly one JSON value on stdout; progress bars
//! and logs go to stderr.

mod annotate;
mod cache;
mod export;
mod ingest;
mod lineage;
mod nightly;
mod query;
mod risk;
mod run;
mod simulate;
mod train;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "sogm",
    version,
    about = "Spatiotemporal occupancy grid maps from robot logs"
)]
pub struct Cli {
    /// Print one JSON object with the result on stdout.
    #[arg(long, global = true)]
    json: bool,
    /// Warehouse root folder, or s3://bucket/prefix, az://container/prefix or gs://bucket/prefix
    /// for a warehouse on an object store (credentials from each cloud's standard environment
    /// variables: AWS_*, AZURE_STORAGE_*, GOOGLE_SERVICE_ACCOUNT*).
    #[arg(long, global = true, default_value = "warehouse")]
    warehouse: PathBuf,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Simulate robot sessions among people and record them as ROS 2 MCAP logs.
    Simulate(simulate::Args),
    /// Ingest MCAP, ROS 1 bag and ROS 2 db3 logs (files or folders) into the warehouse.
    Ingest(ingest::Args),
    /// List topics, types, counts and time range of a log without ingesting it.
    Inspect(ingest::InspectArgs),
    /// A time and topic slice of a log (MCAP, bag, db3) as MCAP with its own schemas (--raw).
    Export(export::Args),
    /// List the sessions the warehouse holds.
    Sessions,
    /// SLAM, ray tracing and labels for every new session; relabels earlier ones.
    Annotate(annotate::Args),
    /// Build or update the 2D frame cache (frames_2d) of every annotated session.
    Cache(cache::Args),
    /// Train the SOGM network (KPConv back-end and 2D front-end; --grids-only for the 2D-only network).
    Train(train::Args),
    /// Measure a warehouse against simulator truth.
    Eval(annotate::EvalArgs),
    /// Pictures (PNG).
    Plot(annotate::PlotArgs),
    /// Run a pipeline file (pipelines/default.toml is the main job); unchanged stages are skipped.
    Run(run::Args),
    /// List the recorded stage runs (the `runs` table).
    Runs(lineage::RunsArgs),
    /// The lineage of a model, a table version or a run: which runs and inputs made it.
    Lineage(lineage::LineageArgs),
    /// Reproduce a train or eval run at the table versions it read, and compare the results.
    Rerun(lineage::RerunArgs),
    /// Spatiotemporal risk map of one frame (a model's prediction or the true future): PNG, and the risk_maps table with --store.
    Risk(risk::Args),
    /// Closed-loop navigation among simulated people: planners with static, constant-velocity, SOGM and true-future predictions.
    Navigate(risk::NavigateArgs),
    /// Markdown and HTML report with PNG plots from the JSON of `eval sogm` and `navigate`.
    Report(risk::ReportArgs),
    /// The model registry: every model with its scores, lineage and aliases; `promote` moves champion / challenger.
    Models(lineage::ModelsArgs),
    /// SQL (polars) over every table and the model registry; `--save-as` keeps the selection as a dataset snapshot.
    Query(query::Args),
    /// The dataset snapshots (`query --save-as`) with their pinned table versions.
    Snapshots,
    /// Checkpoints, vacuum of superseded files and log retention, keeping what snapshots and recent runs read.
    Maintain(query::MaintainArgs),
    /// A read-only local dashboard of the warehouse: sessions, maps, lineage, models, reports, predictions.
    Serve(export::ServeArgs),
    /// Benchmarks that print a table (or JSON with --json).
    Bench(BenchArgs),
}

#[derive(clap::Args, Debug)]
struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Subcommand, Debug)]
enum BenchWhat {
    /// Lidar simulation: rays/s and frames/s.
    Sim(simulate::BenchArgs),
    /// Ingest of a simulated two-minute session: MB/s and points/s.
    Ingest(ingest::BenchArgs),
    /// SLAM frames/s, ray-tracing checks/s, and adding one session to N against it alone.
    Annotate(annotate::BenchArgs),
    /// Milliseconds per training sample on one core.
    Sample(cache::BenchArgs),
    /// Milliseconds per spatiotemporal risk map on one core.
    Srm(risk::BenchArgs),
    /// Training samples/s and inference ms per sample, against a PyTorch script of the same network.
    Train(train::BenchArgs),
    /// The nightly job on N sessions plus a new one, against that session ingested and annotated alone.
    Nightly(nightly::BenchArgs),
    /// Per-session operations (ingest one log, read sessions, query one session, open) at N tiny sessions.
    Scale(ingest::ScaleArgs),
}

/// How a command ended.
pub(crate) enum Outcome {
    Ok,
    /// Finished, but some input was lost (exit code 3).
    DataLoss,
}

pub(crate) struct Ctx {
    pub json: bool,
    pub warehouse: PathBuf,
}

pub(crate) fn emit(ctx: &Ctx, value: &serde_json::Value, human: impl FnOnce() -> String) {
    if ctx.json {
        println!("{value}");
    } else {
        println!("{}", human());
    }
}

/// Runs the CLI; used by `main`.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    // Object-store warehouses hold the tables, the stage lease and the files beside them
    // (`warehouse::files`); the commands that scan or list local folders need a local one.
    let remote_ok = matches!(
        cli.command,
        Command::Simulate(_)
            | Command::Ingest(_)
            | Command::Inspect(_)
            | Command::Sessions
            | Command::Runs(_)
            | Command::Run(_)
            | Command::Annotate(_)
            | Command::Cache(_)
            | Command::Maintain(_)
            | Command::Train(_)
            | Command::Eval(_)
            | Command::Rerun(_)
            | Command::Bench(_)
    );
    if !remote_ok && crate::warehouse::Warehouse::names_object_store(&cli.warehouse) {
        eprintln!(
            "error: --warehouse {} is an object store; this command needs a local warehouse folder (on an object store: ingest, sessions, runs, annotate, cache, train, eval, maintain, run and rerun)",
            cli.warehouse.display()
        );
        return ExitCode::from(2);
    }
    let ctx = Ctx {
        json: cli.json,
        warehouse: cli.warehouse,
    };
    let result = match cli.command {
        Command::Simulate(a) => simulate::run(&ctx, a),
        Command::Ingest(a) => ingest::run(&ctx, a),
        Command::Inspect(a) => ingest::inspect(&ctx, a),
        Command::Export(a) => export::run(&ctx, a),
        Command::Sessions => ingest::sessions(&ctx),
        Command::Annotate(a) => annotate::run(&ctx, a),
        Command::Cache(a) => cache::run(&ctx, a),
        Command::Train(a) => train::run(&ctx, a),
        Command::Eval(a) => annotate::eval(&ctx, a),
        Command::Plot(a) => annotate::plot(&ctx, a),
        Command::Run(a) => run::run(&ctx, a),
        Command::Runs(a) => lineage::runs(&ctx, a),
        Command::Lineage(a) => lineage::lineage(&ctx, a),
        Command::Rerun(a) => lineage::rerun(&ctx, a),
        Command::Models(a) => lineage::models(&ctx, a),
        Command::Risk(a) => risk::run(&ctx, a),
        Command::Navigate(a) => risk::navigate(&ctx, a),
        Command::Report(a) => risk::report(&ctx, a),
        Command::Query(a) => query::run(&ctx, a),
        Command::Snapshots => query::snapshots(&ctx),
        Command::Serve(a) => export::serve(&ctx, a),
        Command::Maintain(a) => query::maintain(&ctx, a),
        Command::Bench(b) => match b.what {
            BenchWhat::Sim(a) => simulate::bench(&ctx, a),
            BenchWhat::Ingest(a) => ingest::bench(&ctx, a),
            BenchWhat::Annotate(a) => annotate::bench(&ctx, a),
            BenchWhat::Sample(a) => cache::bench(&ctx, a),
            BenchWhat::Srm(a) => risk::bench(&ctx, a),
            BenchWhat::Train(a) => train::bench(&ctx, a),
            BenchWhat::Nightly(a) => nightly::bench(&ctx, a),
            BenchWhat::Scale(a) => ingest::bench_scale(&ctx, a),
        },
    };
    match result {
        Ok(Outcome::Ok) => ExitCode::SUCCESS,
        Ok(Outcome::DataLoss) => ExitCode::from(3),
        Err(e) => {
            let mut msg = error_text(&e);
            // Opening the store already names the hint; table operations' errors do not.
            if let Some(hint) = crate::warehouse::Warehouse::credentials_hint(&ctx.warehouse)
                .filter(|h| !msg.contains(h))
            {
                msg.push_str(&format!(" (warehouse {}: {hint})", ctx.warehouse.display()));
            }
            if ctx.json {
                println!("{}", serde_json::json!({ "error": msg }));
            }
            eprintln!("error: {msg}");
            ExitCode::from(1)
        }
    }
}

/// An error and its causes joined by ": ", leaving out a cause whose text the message already
/// holds (object_store and deltalake repeat their sources' texts in their own, so a failed
/// request read four times over).
fn error_text(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// The command line's view of a pipeline run: a progress bar per step on stderr, log lines
/// printed there too.
pub(crate) struct Console<F> {
    bars: F,
}

impl Console<()> {
    pub(crate) fn new() -> Console<impl Fn(&str, u64, u64) + Sync> {
        Console {
            bars: annotate::progress(),
        }
    }
}

impl<F: Fn(&str, u64, u64) + Sync> crate::pipeline::runner::Observer for Console<F> {
    fn progress(&self, what: &str, done: u64, total: u64) {
        (self.bars)(what, done, total)
    }
    fn log(&self, line: &str) {
        eprintln!("{line}");
    }
}

pub(crate) fn bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{msg:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
    ) {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(what.to_string());
    pb
}

#[cfg(test)]
mod tests {
    use super::error_text;

    #[derive(Debug, thiserror::Error)]
    #[error("request failed: {0}")]
    struct Outer(#[source] Inner);
    #[derive(Debug, thiserror::Error)]
    #[error("403 Forbidden")]
    struct Inner;

    #[test]
    fn error_text_names_every_cause_once() {
        // The outer error repeats its source's text, as object_store's do.
        let e = anyhow::Error::new(Outer(Inner)).context("table sessions");
        assert_eq!(
            error_text(&e),
            "table sessions: request failed: 403 Forbidden"
        );
        // A cause that says something new is kept.
        let e = anyhow::Error::new(Inner).context("reading sessions");
        assert_eq!(error_text(&e), "reading sessions: 403 Forbidden");
    }
}
