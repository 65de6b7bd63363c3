//! `sogm bench nightly` (the harness is `bench::nightly`, the job itself `pipeline::nightly`).

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// The nightly pipeline file.
    #[arg(long, default_value = "pipelines/nightly.toml")]
    pipeline: std::path::PathBuf,
    #[command(flatten)]
    s: super::simulate::BenchSessions,
}

pub(crate) fn bench(ctx: &super::Ctx, a: BenchArgs) -> anyhow::Result<super::Outcome> {
    let m = crate::bench::nightly::run(
        &crate::bench::nightly::NightlyOptions {
            // Each step runs this binary, as a user would.
            exe: std::env::current_exe()?,
            pipeline: a.pipeline,
            sessions: a.s.options()?,
        },
        &super::annotate::progress(),
    )?;
    super::emit(ctx, &m.json, || m.table.clone());
    Ok(super::Outcome::Ok)
}
