//! Tables as Markdown and as HTML, and their cells: numbers read from the `--json` results,
//! one decimal or a dash, and a predictor's row in the paper's Table I layout (section IV:
//! AP 1 s, AP 2 s, AP_tot, MSE).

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
/// AP_tot and MSE.
pub(super) fn row_of(name: String, score: &Value) -> Vec<String> {
    let mut row = vec![name];
    row.extend(["ap_1s", "ap_2s", "ap_tot", "mse"].map(|k| fmt1(num(&score[k]))));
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
