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
    /// Also draw the graph as a PNG here.
    #[arg(long)]
    png: Option<PathBuf>,
}

pub(crate) fn lineage(ctx: &Ctx, a: LineageArgs) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let g = lineage::lineage(&wh, &a.target)?;
    if let Some(path) = &a.dot {
        std::fs::write(path, g.dot()).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &a.png {
        g.write_png(path)?;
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

/// Example: `sogm models`, `sogm models promote 3f2a --alias champion`
#[derive(clap::Args, Debug)]
pub struct ModelsArgs {
    #[command(subcommand)]
    action: Option<ModelsAction>,
}

#[derive(clap::Subcommand, Debug)]
enum ModelsAction {
    /// Point an alias (champion or challenger) at a model.
    Promote {
        /// Model folder name under <warehouse>/models/ or a unique prefix.
        model: String,
        #[arg(long, default_value = "champion")]
        alias: String,
        /// Why, kept in the promotion history.
        #[arg(long, default_value = "by hand")]
        reason: String,
    },
}

pub(crate) fn models(ctx: &Ctx, a: ModelsArgs) -> anyhow::Result<Outcome> {
    use crate::warehouse::registry;
    if let Some(ModelsAction::Promote {
        model,
        alias,
        reason,
    }) = a.action
    {
        let id = registry::promote(&ctx.warehouse, &model, &alias, &reason)?;
        emit(
            ctx,
            &serde_json::json!({ "alias": alias, "model": id }),
            || format!("{alias} is now {id}"),
        );
        return Ok(Outcome::Ok);
    }
    let all = crate::eval::models::list(&ctx.warehouse)?;
    emit(ctx, &serde_json::to_value(&all)?, || {
        let mut s = String::from(
            "| model | aliases | network | epochs | validation AP_tot | eval AP_tot | parent | code |\n|---|---|---|---|---|---|---|---|\n",
        );
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
        for m in &all {
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                m.id,
                m.aliases.join(", "),
                match m.kpconv {
                    Some(true) => "3D-2D",
                    Some(false) => "2D-only",
                    None => "?",
                },
                m.epochs_done,
                f(m.val_ap_tot),
                f(m.eval_ap_tot),
                m.parent.as_deref().unwrap_or("-"),
                m.code_version.as_deref().unwrap_or("-")
            );
        }
        if all.is_empty() {
            s = format!(
                "no model under {}: train one (sogm run pipelines/default.toml, or sogm train --out DIR)",
                ctx.warehouse.join("models").display()
            );
        }
        s
    });
    Ok(Outcome::Ok)
}

/// Example: `sogm rerun train-3f9c2a7b-1765590000000` (a run id from `sogm runs`, or a unique
/// prefix).
#[derive(clap::Args, Debug)]
pub struct RerunArgs {
    run_id: String,
}

/// Reproduces a recorded stage run at the table versions it read (`pipeline::rerun`).
pub(crate) fn rerun(ctx: &Ctx, a: RerunArgs) -> anyhow::Result<Outcome> {
    let wh = Warehouse::open(&ctx.warehouse)?;
    let (run_id, result) = crate::pipeline::rerun::rerun(&wh, &a.run_id, &super::Console::new())?;
    emit(
        ctx,
        &serde_json::json!({ "run_id": run_id, "result": result }),
        || format!("rerun of {run_id} at its input versions: {result:#}"),
    );
    Ok(Outcome::Ok)
}
