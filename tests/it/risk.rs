//! Risk maps and closed-loop navigation through the `sogm` binary.

use crate::util::{annotated_warehouse, short_config, sogm_status};
use serde_json::Value;
use std::path::Path;

#[test]
fn closed_loop_episodes_are_reproducible_and_every_planner_reaches_the_table() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let args = [
        "navigate",
        "--episodes",
        "1",
        "--behaviours",
        "bouncer,flow",
        "--planners",
        "static,constant_velocity,constant_velocity_truth,oracle",
        "--actors",
        "12",
        "--max-time",
        "12",
        "--delay-ms",
        "100",
    ];
    let (code, first, err) = sogm_status(&wh, &args);
    assert_eq!(code, 0, "{err}");
    let rows = first["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 8, "4 planners x 2 behaviours: {rows:?}");
    for r in rows {
        assert_eq!(r["episodes"], 1);
        let path = r["mean_path_length_m"].as_f64().expect("path");
        // 12 s at up to 1 m/s: the robot moved, and not faster than it can.
        assert!(path > 2.0 && path < 12.5, "{r}");
        assert!(
            r["mean_min_distance_m"]
                .as_f64()
                .expect("distance")
                .is_finite()
        );
    }
    // A fixed delay makes every episode deterministic: the same table twice (all but the
    // measured wall time of the predictions).
    let (_, again, _) = sogm_status(&wh, &args);
    let strip = |v: &Value| -> Vec<Value> {
        v["episodes"]
            .as_array()
            .expect("episodes")
            .iter()
            .map(|e| {
                let mut e = e.clone();
                e.as_object_mut()
                    .expect("object")
                    .remove("mean_prediction_ms");
                e
            })
            .collect()
    };
    assert_eq!(strip(&first), strip(&again));
    // A wrong planner name is refused with the names it takes.
    let (code, _, err) = sogm_status(&wh, &["navigate", "--planners", "teb"]);
    assert_eq!(code, 1);
    assert!(
        err.contains(
            "static, constant_velocity, sogm, static_truth, constant_velocity_truth, oracle"
        ),
        "{err}"
    );
}

#[test]
fn a_trained_network_drives_the_sogm_planner_and_risk_maps_are_stored_once() {
    use sogm::sogm::SogmConfig;
    let dir = tempfile::tempdir().expect("tmp");
    let (_, wh) = annotated_warehouse(&short_config(61, 6.0), dir.path());
    sogm::sogm::build_cache(&wh, &SogmConfig::default(), &|_, _, _| {}).expect("cache");
    let root = wh.root().to_path_buf();
    drop(wh);

    // The true future's risk map: a PNG, and rows in risk_maps that a rerun replaces.
    let png = dir.path().join("risk.png");
    let (code, r, err) = sogm_status(
        &root,
        &["risk", "--out", png.to_str().expect("utf8"), "--store"],
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(r["layers"], 31);
    assert!(png.exists());
    let rows = r["rows_stored"].as_u64().expect("rows");
    assert!(rows > 1000, "{r}");
    let (_, again, _) = sogm_status(
        &root,
        &["risk", "--out", png.to_str().expect("utf8"), "--store"],
    );
    let wh = sogm::warehouse::Warehouse::open(&root).expect("open");
    let stored: usize = wh
        .read(sogm::warehouse::Table::RiskMaps, None)
        .expect("read")
        .iter()
        .map(|b| b.num_rows())
        .sum();
    assert_eq!(
        stored as u64, rows,
        "the second run replaced the first one's rows"
    );
    assert_eq!(
        again["rows_stored"], r["rows_stored"],
        "same input, same map"
    );
    drop(wh);

    // A small 2D-only network, then the SOGM planner on it for one short episode.
    let model = dir.path().join("model");
    let m = model.to_str().expect("utf8");
    let (code, _, err) = sogm_status(
        &root,
        &[
            "train",
            "--grids-only",
            "--epochs",
            "1",
            "--steps",
            "2",
            "--batch",
            "1",
            "--out",
            m,
        ],
    );
    assert_eq!(code, 0, "{err}");
    let (code, nav, err) = sogm_status(
        &root,
        &[
            "navigate",
            "--model",
            m,
            "--episodes",
            "1",
            "--behaviours",
            "wanderer",
            "--planners",
            "sogm",
            "--actors",
            "8",
            "--max-time",
            "4",
            "--delay-ms",
            "100",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let e = &nav["episodes"][0];
    assert_eq!(e["planner"], "sogm");
    assert_eq!(e["predictions"], 40, "one prediction per 0.1 s: {e}");
    assert!(e["path_length_m"].as_f64().expect("path") > 0.5, "{e}");

    // The report from the JSON of eval and navigate: tables in the paper's layout and plots.
    let (code, ev, err) = sogm_status(&root, &["eval", "sogm", "--model", m, "--baseline-2d", m]);
    assert_eq!(code, 0, "{err}");
    assert!(ev["ap_tot"].is_number() || ev["ap_tot"].is_null());
    for b in [
        "static",
        "constant_velocity",
        "static_annotated",
        "constant_velocity_annotated",
        "2d_only",
        "true_future",
    ] {
        assert!(
            ev["baselines"][b]["ap_per_step"]
                .as_array()
                .is_some_and(|a| a.len() == 30),
            "{b}: {}",
            ev["baselines"]
        );
    }
    assert_eq!(
        ev["baselines"]["true_future"]["pr_1s"]
            .as_array()
            .map(Vec::len),
        Some(100)
    );
    let (ev_path, nav_path, out) = (
        dir.path().join("eval.json"),
        dir.path().join("nav.json"),
        dir.path().join("report"),
    );
    std::fs::write(&ev_path, ev.to_string()).expect("write");
    std::fs::write(&nav_path, nav.to_string()).expect("write");
    let (code, rep, err) = sogm_status(
        &root,
        &[
            "report",
            "--eval",
            ev_path.to_str().expect("utf8"),
            "--navigate",
            nav_path.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
            "--model",
            m,
            "--frames",
            "5",
        ],
    );
    assert_eq!(code, 0, "{err}");
    // The prediction panels and the GIF of five frames.
    assert!(md_has_picture(&out, "panels.png") && md_has_picture(&out, "predictions.gif"));
    let gif = std::fs::File::open(out.join("predictions.gif")).expect("gif");
    let frames = image::AnimationDecoder::into_frames(
        image::codecs::gif::GifDecoder::new(std::io::BufReader::new(gif)).expect("a GIF"),
    )
    .count();
    assert_eq!(frames, 5);
    let md = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    assert!(
        md.contains("| predictor | AP 1 s | AP 2 s | AP_tot | MSE (1e-4) |"),
        "{md}"
    );
    assert!(
        md.contains(
            "| predictor | AP 1 s | AP 2 s | AP_tot | MSE (1e-4) | soft IoU | AP_tot visible | AP_tot occluded | ECE |"
        ),
        "{md}"
    );
    // The truth is perfect by every measure: AP and soft IoU 100, no error, calibrated.
    assert!(
        md.contains("| true_future | 100.0 | 100.0 | 100.0 | 0.0 | 100.0 |"),
        "{md}"
    );
    assert!(
        md.contains("- `constant_velocity_annotated`: reference that sees the future"),
        "{md}"
    );
    assert!(
        md_has_picture(&out, "calibration.png") && md_has_picture(&out, "soft_iou_vs_time.png")
    );
    assert!(md.contains("| sogm | wanderer | 1 |"), "{md}");
    for png in rep["pngs"]
        .as_array()
        .expect("pngs")
        .iter()
        .filter(|p| p.as_str().is_some_and(|p| p.ends_with(".png")))
    {
        let img = image::open(png.as_str().expect("path")).expect("a readable PNG");
        assert!(img.width() >= 700, "{png}");
    }
    // A wrong input is named.
    let (code, _, err) = sogm_status(
        &root,
        &[
            "report",
            "--eval",
            nav_path.to_str().expect("utf8"),
            "--out",
            out.to_str().expect("utf8"),
        ],
    );
    assert_eq!(code, 1);
    assert!(err.contains("sogm eval sogm --json"), "{err}");
}

fn md_has_picture(out: &Path, name: &str) -> bool {
    out.join(name).exists()
        && std::fs::read_to_string(out.join("report.md"))
            .is_ok_and(|md| md.contains(&format!("]({name})")))
}
