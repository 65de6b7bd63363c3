//! Tables as Markdown and as HTML, and their cells: numbers read from the `--json` results,
//! one decimal or a dash, and an evaluated predictor's row in the paper's Table I layout (section IV:
//! AP 1 s, AP 2 s, AP_tot, MSE).

use crate::eval::sogm::PredictorScore;
use serde_json::Value;
use std::fmt::Write as _;

pub(super) fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

pub(super) fn fmt1(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "-".into()
    }
}

/// A table row in the paper's Table I layout: the name, then a predictor's AP 1 s, AP 2 s,
/// AP_tot and MSE (dashes for a row that has no such predictor, like a run without a model).
pub(super) fn row_of(name: String, score: Option<&PredictorScore>) -> Vec<String> {
    let mut row = vec![name];
    let cells = score.map_or([f64::NAN; 4], |s| [s.ap_1s, s.ap_2s, s.ap_tot, s.mse]);
    row.extend(cells.map(fmt1));
    row
}

/// A table as Markdown and as HTML.
pub(super) struct Table {
    pub(super) head: Vec<String>,
    pub(super) rows: Vec<Vec<String>>,
}

impl Table {
    pub(super) fn markdown(&self) -> String {
        let mut s = format!(
            "| {} |\n|{}\n",
            self.head.join(" | "),
            "---|".repeat(self.head.len())
        );
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }
    pub(super) fn html(&self) -> String {
        let esc = |t: &str| t.replace('&', "&amp;").replace('<', "&lt;");
        let mut s = String::from("<table>\n<tr>");
        for h in &self.head {
            let _ = write!(s, "<th>{}</th>", esc(h));
        }
        s.push_str("</tr>\n");
        for r in &self.rows {
            s.push_str("<tr>");
            for c in r {
                let _ = write!(s, "<td>{}</td>", esc(c));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
        s
    }
}
