//! `sogm runs` and `sogm lineage`.

use super::{Ctx, Outcome, emit};
use crate::pipeline::lineage;
use crate::warehouse::Warehouse;
use std::path::PathBuf;

/// Example: `sogm runs --stage train`
#[derive(clap::Args, Debug)]
pub struct RunsArgs {
    /// Only runs of this stage.
    #[arg(long)]
    stage: Option<String>,
}

pub(crate) fn runs(ctx: &Ctx, a: RunsArgs) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let all: Vec<lineage::RunRecord> = lineage::runs(&wh)?
        .into_iter()
        .filter(|r| a.stage.as_ref().is_none_or(|s| *s == r.stage))
        .collect();
    emit(ctx, &serde_json::to_value(&all)?, || {
        let mut s = String::from(
            "| run | stage | status | key | seconds | outputs |\n|---|---|---|---|---|---|\n",
        );
        for r in &all {
            let outs: Vec<String> = r.outputs.iter().map(|(k, v)| format!("{k}@{v}")).collect();
            s += &format!(
                "| {} | {} | {} | {} | {:.1} | {} |\n",
                r.run_id,
                r.stage,
                r.status,
                &r.key[..12],
                r.seconds,
                outs.join(" ")
            );
        }
        s
    });
    Ok(Outcome::Ok)
}

/// Example: `sogm lineage 3f9c2a7b01d4e6f8 --dot lineage.dot` (a model folder name under
/// `<warehouse>/models/`), `sogm lineage labels@4`, or a run id from `sogm runs`.
#[derive(clap::Args, Debug)]
pub struct LineageArgs {
    /// A model (folder name), `table@version` or a run id.
    target: String,
    /// Also write the graph as Graphviz DOT here.
    #[arg(long)]
    dot: Option<PathBuf>,
}

pub(crate) fn lineage(ctx: &Ctx, a: LineageArgs) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let g = lineage::lineage(&wh, &a.target)?;
    if let Some(path) = &a.dot {
        std::fs::write(path, g.dot()).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    emit(ctx, &serde_json::to_value(&g)?, || {
        let mut s = format!("lineage of {}\n", a.target);
        for r in &g.runs {
            let outs: Vec<String> = r.outputs.iter().map(|(k, v)| format!("{k}@{v}")).collect();
            let ins: Vec<String> = r.inputs.iter().map(|(k, v)| format!("{k}@{v}")).collect();
            s += &format!(
                "{} ({}, key {}, code {})\n  wrote {}\n  read  {}\n",
                r.run_id,
                r.stage,
                &r.key[..12],
                r.code_version,
                outs.join(" "),
                ins.join(" ")
            );
        }
        for (art, by) in &g.nodes {
            if by.is_none() {
                s += &format!("{art}: written outside a pipeline run\n");
            }
        }
        s
    });
    Ok(Outcome::Ok)
}
