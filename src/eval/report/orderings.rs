//! The orderings the paper reports (section IV, Table I) checked on ablation rows, with a
//! verdict that says so when the table, at one decimal, cannot tell two numbers apart.

use crate::eval::sogm::SogmEval;

/// How an expected ordering came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Holds,
    Fails,
    /// The two numbers are within 0.1 AP points: the table, at one decimal, cannot tell them
    /// apart, and neither can this check.
    TooClose,
}

impl Verdict {
    /// `x` above `y` (AP in points).
    fn above(x: f64, y: f64) -> Verdict {
        if (x - y).abs() < 0.1 {
            Verdict::TooClose
        } else if x > y {
            Verdict::Holds
        } else {
            Verdict::Fails
        }
    }

    pub(super) fn text(self) -> &'static str {
        match self {
            Verdict::Holds => "yes",
            Verdict::Fails => "**no**",
            Verdict::TooClose => "undecided (within 0.1)",
        }
    }
}

/// The orderings the paper reports (section IV, Table I), checked on ablation rows: (what,
/// verdict, the numbers). Rows are found by the names `pipelines/ablation.toml` gives them; a
/// check whose rows are missing or unscored is left out.
pub fn orderings(rows: &[(String, SogmEval)]) -> Vec<(String, Verdict, String)> {
    let ap = |name: &str, predictor: &str| -> Option<f64> {
        rows.iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, e)| e.ap_tot(predictor))
    };
    let base = "base [train]";
    let mut out = Vec::new();
    // Every network row above the online static baseline: a network that has learnt anything
    // of the present beats repeating it.
    if let Some(st) = ap(base, "static") {
        let nets: Vec<(String, f64)> = rows
            .iter()
            .filter_map(|(n, e)| Some((n.clone(), e.ap_tot("model")?)))
            .collect();
        if !nets.is_empty() {
            let (low, lv) = nets
                .iter()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .cloned()
                .unwrap_or_default();
            out.push((
                "every network row above static (AP_tot)".into(),
                Verdict::above(lv, st),
                format!("lowest {low} {lv:.2} vs {st:.2}"),
            ));
        }
    }
    let chain = [
        ("3D-2D", ap(base, "model")),
        ("2D-only", ap("2D-only (past grids)", "model")),
        ("constant velocity", ap(base, "constant_velocity")),
        ("static", ap(base, "static")),
    ];
    for w in chain.windows(2) {
        if let ((a, Some(x)), (b, Some(y))) = (w[0], w[1]) {
            out.push((
                format!("{a} above {b} (AP_tot)"),
                Verdict::above(x, y),
                format!("{x:.2} vs {y:.2}"),
            ));
        }
    }
    if let Some(active) = ap(base, "model") {
        for other in ["GT-Mask", "No Mask"] {
            if let Some(o) = ap(other, "model") {
                // "At least": a tie holds.
                let v = match Verdict::above(active, o) {
                    Verdict::TooClose => Verdict::Holds,
                    v => v,
                };
                out.push((
                    format!("Active-Mask at least {other}"),
                    v,
                    format!("{active:.2} vs {o:.2}"),
                ));
            }
        }
    }
    if let Some(shared) = ap("shared weights", "model") {
        let others: Vec<f64> = rows
            .iter()
            .filter(|(n, _)| n != "shared weights")
            .filter_map(|(_, e)| e.ap_tot("model"))
            .collect();
        if !others.is_empty() {
            let lowest = others.iter().copied().fold(f64::INFINITY, f64::min);
            out.push((
                "shared weights lowest of the networks".into(),
                Verdict::above(lowest, shared),
                format!("{shared:.2} vs the others' lowest {lowest:.2}"),
            ));
        }
    }
    // Not the paper's. The base is the platform's network (the flow head reading the online
    // tracker, `pipelines/ablation.toml`): does it beat the paper's blocks in its place, does
    // reading the tracker help, does it beat the paper's own network, and does it beat the
    // tracker it reads?
    if let Some(b) = ap(base, "model") {
        for (what, row) in [
            ("flow head above the paper's blocks", "paper's blocks"),
            ("tracker input helps", "no tracker input"),
            ("the base above the paper's network", "the paper's network"),
        ] {
            if let Some(o) = ap(row, "model") {
                out.push((
                    format!("{what} (AP_tot)"),
                    Verdict::above(b, o),
                    format!("{b:.2} vs {o:.2}"),
                ));
            }
        }
        if let Some(cv) = ap(base, "constant_velocity") {
            out.push((
                "the base above constant velocity (AP_tot)".into(),
                Verdict::above(b, cv),
                format!("{b:.2} vs {cv:.2}"),
            ));
        }
    }
    if let Some(m) = rows
        .iter()
        .find(|(n, _)| n == base)
        .and_then(|(_, e)| e.model())
    {
        let (a1, a2) = (m.ap_1s, m.ap_2s);
        if a1.is_finite() && a2.is_finite() {
            out.push((
                "AP falls with the horizon (1 s above 2 s)".into(),
                Verdict::above(a1, a2),
                format!("{a1:.2} vs {a2:.2}"),
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, model: f64, cv: f64, st: f64, a1: f64, a2: f64) -> (String, SogmEval) {
        let p = |v: f64| {
            serde_json::json!({ "ap_tot": v, "ap_1s": a1, "ap_2s": a2, "mse": 0.0,
                "ap_per_step": [], "pr_1s": [], "pr_2s": [] })
        };
        let ev = serde_json::json!({ "sessions": [], "frames": 1, "ap_now": {},
            "predictors": { "model": p(model), "constant_velocity": p(cv), "static": p(st) } });
        (
            name.to_string(),
            serde_json::from_value(ev).expect("an evaluation"),
        )
    }

    #[test]
    fn orderings_say_which_of_the_papers_expectations_hold() {
        let rows = vec![
            row("base [train]", 30.0, 10.0, 5.0, 40.0, 20.0),
            row("2D-only (past grids)", 20.0, 10.0, 5.0, 0.0, 0.0),
            row("GT-Mask", 31.0, 10.0, 5.0, 0.0, 0.0),
            row("No Mask", 12.0, 10.0, 5.0, 0.0, 0.0),
            row("shared weights", 11.0, 10.0, 5.0, 0.0, 0.0),
            row("paper's blocks", 12.0, 10.0, 5.0, 0.0, 0.0),
            row("no tracker input", 35.0, 10.0, 5.0, 0.0, 0.0),
        ];
        let got: Vec<(String, Verdict)> = orderings(&rows)
            .into_iter()
            .map(|(w, h, _)| (w, h))
            .collect();
        use Verdict::{Fails, Holds, TooClose};
        let expect = [
            ("every network row above static (AP_tot)", Holds),
            ("3D-2D above 2D-only (AP_tot)", Holds),
            ("2D-only above constant velocity (AP_tot)", Holds),
            ("constant velocity above static (AP_tot)", Holds),
            ("Active-Mask at least GT-Mask", Fails),
            ("Active-Mask at least No Mask", Holds),
            ("shared weights lowest of the networks", Holds),
            ("flow head above the paper's blocks (AP_tot)", Holds),
            ("tracker input helps (AP_tot)", Fails),
            ("the base above constant velocity (AP_tot)", Holds),
            ("AP falls with the horizon (1 s above 2 s)", Holds),
        ];
        assert_eq!(got, expect.map(|(w, h)| (w.to_string(), h)).to_vec());
        // Networks that all sit near 0 cannot be ranked: 0.03 against 0.01 is undecided, and
        // a tie satisfies "at least".
        let flat = vec![
            row("base [train]", 0.01, 9.0, 1.8, 0.0, 0.0),
            row("2D-only (past grids)", 0.03, 9.0, 1.8, 0.0, 0.0),
            row("No Mask", 0.02, 9.0, 1.8, 0.0, 0.0),
        ];
        let got: Vec<Verdict> = orderings(&flat).into_iter().map(|c| c.1).collect();
        assert_eq!(got, [Fails, TooClose, Fails, Holds, Holds, Fails, TooClose]);
        // Unscored (NaN) or missing rows leave their checks out.
        let few = vec![row("base [train]", f64::NAN, 10.0, 5.0, f64::NAN, 1.0)];
        let got: Vec<String> = orderings(&few).into_iter().map(|c| c.0).collect();
        assert_eq!(got, ["constant velocity above static (AP_tot)"]);
    }
}
