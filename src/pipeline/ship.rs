//! The shipped model: `sogm run pipelines/pretrain.toml` trains it in its own warehouse and
//! writes it to `pretrained/<name>/` with a model card; `[train] pretrained` makes the main and
//! nightly jobs fine-tune from it.

use super::runner::{Observer, RunError};
use crate::eval::sogm::SogmEval;
use crate::model::checkpoint::CheckpointRecord;
use crate::pipeline::{Pipeline, PretrainConfig};
use crate::train::TrainConfig;
use crate::warehouse::registry::ModelCard;
use serde_json::json;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `train` with its shipped starting point resolved: when `pretrained` names a folder that
/// holds a model and nothing else is set to start from, the run fine-tunes from it, with its
/// architecture. Also returns the shipped weights' id (an input of the train stage).
pub fn resolve(
    train: &TrainConfig,
    obs: &dyn Observer,
) -> Result<(TrainConfig, Option<String>), RunError> {
    let mut t = train.clone();
    let Some(dir) = train.pretrained.clone() else {
        return Ok((t, None));
    };
    if train.init_from.is_some() {
        return Ok((t, None));
    }
    if !dir.join("checkpoint.safetensors").exists() {
        obs.log(&format!(
            "train: no shipped model in {} (make it with `sogm run pipelines/pretrain.toml`): training from scratch",
            dir.display()
        ));
        return Ok((t, None));
    }
    t.model = CheckpointRecord::read(&dir)
        .map_err(|e| RunError::Usage(format!("shipped model: {e}")))?
        .model;
    obs.log(&format!(
        "train: fine-tuning the shipped model {}",
        dir.display()
    ));
    t.init_from = Some(dir.clone());
    let id = crate::warehouse::registry::weights_id(&dir)?;
    Ok((t, Some(id)))
}

/// Writes the model of `model_dir` (the pretraining run's) to `<pre.dir>/<pre.name>/`: weights,
/// settings, lineage, learning curve (`epochs.jsonl` and a PNG), scores (`eval.json`) and the
/// model card (`README.md`). Written beside and renamed over, so a folder is never half new.
pub fn ship(
    pipeline_file: &Path,
    p: &Pipeline,
    pre: &PretrainConfig,
    model_dir: &Path,
    main_eval: &SogmEval,
    heldout: &[(String, SogmEval)],
) -> Result<PathBuf, RunError> {
    let out = pre.dir.join(&pre.name);
    let tmp = pre.dir.join(format!("{}.partial", pre.name));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| RunError::io(&tmp, e))?;
    for f in [
        "checkpoint.safetensors",
        "checkpoint.json",
        "lineage.json",
        "epochs.jsonl",
    ] {
        let from = model_dir.join(f);
        std::fs::copy(&from, tmp.join(f)).map_err(|e| RunError::io(&from, e))?;
    }
    let curve = crate::train::learning_curve(model_dir);
    let points: Vec<(f64, f64)> = curve
        .iter()
        .filter_map(|e| e.val_ap_tot.map(|v| (e.samples_seen as f64, v)))
        .collect();
    let last_x = points.last().map_or(1.0, |p| p.0);
    let mut series = vec![("model".to_string(), points)];
    if let Some(cv) = main_eval.ap_tot("constant_velocity") {
        series.push((
            "constant_velocity".to_string(),
            vec![(0.0, cv), (last_x, cv)],
        ));
    }
    crate::eval::report::curve_png(
        &tmp.join("learning_curve.png"),
        &format!("Validation AP_tot of {}", pre.name),
        "samples seen",
        &series,
    )?;
    let heldout_json: std::collections::BTreeMap<&str, &SogmEval> =
        heldout.iter().map(|(n, e)| (n.as_str(), e)).collect();
    let eval_path = tmp.join("eval.json");
    std::fs::write(
        &eval_path,
        serde_json::to_string_pretty(&json!({ "validation": main_eval, "heldout": heldout_json }))?,
    )
    .map_err(|e| RunError::io(&eval_path, e))?;
    let lineage = ModelCard::read(model_dir)?;
    let state = CheckpointRecord::read(model_dir)
        .map_err(|e| RunError::Usage(format!("the model to ship: {e}")))?;
    let card_path = tmp.join("README.md");
    std::fs::write(
        &card_path,
        card(
            pipeline_file,
            p,
            pre,
            &curve,
            lineage.as_ref(),
            &state,
            main_eval,
            heldout,
        ),
    )
    .map_err(|e| RunError::io(&card_path, e))?;
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(|e| RunError::io(&out, e))?;
    }
    std::fs::rename(&tmp, &out).map_err(|e| RunError::io(&out, e))?;
    Ok(out)
}

/// The model card.
#[allow(clippy::too_many_arguments)]
fn card(
    pipeline_file: &Path,
    p: &Pipeline,
    pre: &PretrainConfig,
    curve: &[crate::train::EpochReport],
    lineage: Option<&ModelCard>,
    state: &CheckpointRecord,
    main_eval: &SogmEval,
    heldout: &[(String, SogmEval)],
) -> String {
    let mut md = format!("# {}\n\n", pre.name);
    let file = pipeline_file.file_name().map_or_else(
        || "pretrain.toml".into(),
        |f| f.to_string_lossy().into_owned(),
    );
    let _ = writeln!(
        md,
        "A SOGM network shipped with sogm: `sogm run pipelines/{file}` trained it, in its own warehouse (`<warehouse>/pretrain/{}/`), and wrote this folder. The main job and the nightly job fine-tune from it (`[train] pretrained`); `sogm eval sogm --model pretrained/{}` scores it on any annotated warehouse.\n",
        pre.name, pre.name
    );
    md.push_str("## How it was made\n\n");
    let _ = writeln!(md, "- pipeline: `pipelines/{file}` (`{}`)", p.name);
    let _ = writeln!(
        md,
        "- code: `{}`",
        lineage.map_or("unknown", |c| c.code_version.as_str())
    );
    if let Some(s) = &p.simulate {
        let _ = writeln!(
            md,
            "- data: {} simulated sessions of {} s in the `{}` world, `{}` crowd of {} people, simulator seed {} (the main job's sessions use other seeds)",
            s.sessions,
            s.duration_s,
            crate::pipeline::world_name(&s.world),
            s.scenario.name(),
            s.actors,
            s.seed
        );
    }
    let _ = writeln!(
        md,
        "- training: seed {}, {} epochs of {} steps of up to {} samples, {:?} at lr {}, validation every {} epochs on the last {} session(s), which it never trained on",
        p.train.seed,
        p.train.epochs,
        p.train.steps_per_epoch,
        p.train.batch,
        p.train.optimizer,
        p.train.lr,
        p.train.val_every,
        p.train.val_sessions
    );
    if let Some(sel) = &state.selected {
        let epoch = sel.epoch.map_or_else(
            || "the starting weights".to_string(),
            |e| format!("epoch {}", e + 1),
        );
        let _ = writeln!(
            md,
            "- checkpoint: {epoch}, the best validated one on the {} session(s) before the validation ones, which it never trained on (AP_tot {:.2} there); the last epoch's weights are not shipped",
            p.train.select_sessions, sel.select_ap_tot
        );
    }
    if state.calibration.is_some() {
        let _ = writeln!(
            md,
            "- calibration: per-step Platt scaling fitted on those choosing sessions (`model_calibrated` below); exports, the dashboard and report panels show the calibrated probabilities, the risk maps and the planner read the raw ones unless `[risk] calibrated`"
        );
    }
    let _ = writeln!(
        md,
        "- network: `{}`",
        serde_json::to_string(&p.train.model).unwrap_or_default()
    );
    if let Some(last) = curve.last() {
        let threads = rayon::current_num_threads();
        let _ = writeln!(
            md,
            "- samples seen: {}; training time {:.2} h of wall time on {threads} threads ({:.2} CPU hours), validation left out",
            last.samples_seen,
            last.train_seconds / 3600.0,
            last.train_seconds * threads as f64 / 3600.0
        );
    }
    md.push_str("\nTo make it again: `sogm run pipelines/pretrain.toml` (it resumes from its last checkpoint when interrupted; the folder is rewritten when the run ends). Training on a CPU is not bit-reproducible from run to run (thread timing in burn's back-end), so a new run gives a model of the same quality, not the same bytes.\n\n");
    md.push_str(
        "## Learning curve\n\n![validation AP_tot against samples seen](learning_curve.png)\n\n",
    );
    md.push_str("## Scores (dynamic channel, AP and soft IoU in %)\n\n");
    md.push_str("| sessions | predictor | AP 1 s | AP 2 s | AP_tot | soft IoU | ECE |\n|---|---|---|---|---|---|---|\n");
    let mut rows: Vec<(String, &SogmEval)> = vec![("validation".into(), main_eval)];
    let world = p
        .heldout
        .as_ref()
        .map_or_else(|| "world".into(), |h| h.name());
    for (_, e) in heldout {
        rows.push((format!("held-out {world} world"), e));
    }
    for (what, e) in rows {
        for pr in [
            "model",
            "model_calibrated",
            "constant_velocity",
            "static",
            "constant_velocity_annotated",
        ] {
            let Some(s) = e.score(pr) else {
                continue;
            };
            let f = |v: f64| {
                if v.is_finite() {
                    format!("{v:.1}")
                } else {
                    "-".into()
                }
            };
            let _ = writeln!(
                md,
                "| {what} | {pr} | {} | {} | {} | {} | {} |",
                f(s.ap_1s),
                f(s.ap_2s),
                f(s.ap_tot),
                f(s.soft_iou),
                f(s.ece)
            );
        }
    }
    md.push_str("\n`constant_velocity` and `static` are the online baselines (the sweeps up to t only); `constant_velocity_annotated` reads the annotation's labels, derived from the whole session.\n");
    md
}
