//! The dashboard's HTML: one function per page, every value escaped, no external asset (the
//! stylesheet and script are compiled into the binary and served under `/assets/`).

use super::data::{ReportDir, SessionRow, TimelineFrame};
use crate::eval::models::ModelEntry;
use crate::geom::label::NAMES;
use crate::pipeline::lineage::Lineage;
use std::collections::BTreeMap;
use std::fmt::Write;

/// Label colours, in `labels::NAMES` order (the map picture's palette).
const COLOURS: [&str; 5] = ["#5a5a5a", "#c8a064", "#1ea03c", "#963cc8", "#e0302c"];

pub(crate) fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn page(title: &str, body: &str) -> String {
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{t} · sogm</title><link rel=\"icon\" href=\"data:,\">\
         <link rel=\"stylesheet\" href=\"/assets/style.css\"></head>\
         <body><header><a class=\"brand\" href=\"/\">sogm</a><nav><a href=\"/\">Sessions</a>\
         <a href=\"/models\">Models</a><a href=\"/reports\">Reports</a></nav>\
         <span class=\"ro\">read-only</span></header><main><h1>{t}</h1>{body}</main>\
         <script src=\"/assets/app.js\"></script></body></html>\n",
        t = esc(title)
    )
}

pub fn error(code: u16, msg: &str) -> String {
    page(
        &format!("{code}"),
        &format!(
            "<p class=\"error\">{}</p><p><a href=\"/\">Sessions</a></p>",
            esc(msg)
        ),
    )
}

fn short(id: &str) -> &str {
    &id[..id.len().min(16)]
}

/// A bar of label shares: one coloured segment per label, widths in percent.
fn share_bar(shares: &BTreeMap<String, f64>) -> String {
    let mut s = String::from("<span class=\"bar\">");
    for (name, colour) in NAMES.iter().zip(COLOURS) {
        if let Some(v) = shares.get(*name).filter(|v| **v > 0.0) {
            let _ = write!(
                s,
                "<i style=\"width:{:.2}%;background:{colour}\" title=\"{name} {:.1}%\"></i>",
                v * 100.0,
                v * 100.0
            );
        }
    }
    s + "</span>"
}

fn legend() -> String {
    let mut s = String::from("<p class=\"legend\">");
    for (name, colour) in NAMES.iter().zip(COLOURS) {
        let _ = write!(
            s,
            "<span><i style=\"background:{colour}\"></i>{name}</span>"
        );
    }
    s + "</p>"
}

pub fn sessions(rows: &[SessionRow]) -> String {
    let mut b = String::new();
    let _ = write!(
        b,
        "<p>{} sessions. <input id=\"filter\" type=\"search\" placeholder=\"filter: id, log, \
         status\" aria-label=\"filter sessions\"></p>{}",
        rows.len(),
        legend()
    );
    b += "<table id=\"sessions\" class=\"filterable\"><thead><tr><th>session</th><th>log</th>\
          <th>format</th><th>status</th><th class=\"n\">frames</th><th class=\"n\">points</th>\
          <th class=\"n\">duration</th><th>labels</th><th class=\"n\">dynamic</th></tr></thead>\
          <tbody>";
    for r in rows {
        let dynamic = r.label_shares.get("dynamic").copied();
        let _ = write!(
            b,
            "<tr><td><a href=\"/sessions/{id}\"><code>{s}</code></a></td><td>{log}</td>\
             <td>{fmt}</td><td>{st}</td><td class=\"n\">{f}</td><td class=\"n\">{p}</td>\
             <td class=\"n\">{d:.1} s</td><td>{bar}</td><td class=\"n\">{dy}</td></tr>",
            id = esc(&r.session_id),
            s = esc(short(&r.session_id)),
            log = esc(&r.source_path),
            fmt = esc(&r.format),
            st = esc(&r.status),
            f = r.frames,
            p = r.points,
            d = r.duration_s,
            bar = share_bar(&r.label_shares),
            dy = dynamic.map_or("–".into(), |v| format!("{:.2}%", v * 100.0)),
        );
    }
    b += "</tbody></table>";
    if rows.is_empty() {
        b += "<p>No session yet: <code>sogm ingest LOGS</code> adds some.</p>";
    }
    page("Sessions", &b)
}

/// The per-frame label shares as a stacked SVG chart over the session's time.
fn timeline_svg(frames: &[TimelineFrame]) -> String {
    let (w, h) = (900.0f64, 160.0f64);
    let t_end = frames.last().map_or(1.0, |f| f.t_s.max(1e-3));
    let bw = (w / frames.len().max(1) as f64).max(1.0);
    let mut s = format!(
        "<svg id=\"timeline\" viewBox=\"0 0 {w} {hh}\" width=\"100%\" role=\"img\" \
         aria-label=\"label shares per frame\">",
        hh = h + 20.0
    );
    for f in frames {
        let total: u64 = f.points.values().sum();
        if total == 0 {
            continue;
        }
        let x = f.t_s / t_end * (w - bw);
        let mut y = h;
        for (name, colour) in NAMES.iter().zip(COLOURS) {
            let n = f.points.get(*name).copied().unwrap_or(0);
            if n == 0 {
                continue;
            }
            // Dynamic points are a few percent: drawn 10x so that people show.
            let scale = if *name == "dynamic" { 10.0 } else { 1.0 };
            let hgt = (n as f64 / total as f64 * h * scale).min(y);
            y -= hgt;
            let _ = write!(
                s,
                "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{bw:.2}\" height=\"{hgt:.1}\" \
                 fill=\"{colour}\"><title>frame {} at {:.1} s: {name} {n}</title></rect>",
                f.frame, f.t_s
            );
        }
    }
    let _ = write!(
        s,
        "<text x=\"0\" y=\"{ty}\" font-size=\"12\">0 s</text><text x=\"{w}\" y=\"{ty}\" \
         font-size=\"12\" text-anchor=\"end\">{t_end:.1} s</text></svg>",
        ty = h + 16.0
    );
    s
}

pub fn session(s: &SessionRow, frames: &[TimelineFrame], models: &[String]) -> String {
    let id = esc(&s.session_id);
    let mut b = format!(
        "<p><code>{id}</code> from <code>{log}</code> ({fmt}, {st}): {f} frames, {p} points, \
         {d:.1} s. <a class=\"button\" href=\"/sessions/{id}/export.mcap\" download>MCAP for \
         Foxglove or Lichtblick</a></p>",
        log = esc(&s.source_path),
        fmt = esc(&s.format),
        st = esc(&s.status),
        f = s.frames,
        p = s.points,
        d = s.duration_s
    );
    if s.label_shares.is_empty() {
        b += "<p>Not annotated yet: <code>sogm annotate</code> labels it.</p>";
    } else {
        let _ = write!(
            b,
            "<h2>Labelled map</h2><p>{}</p><img id=\"map\" class=\"map\" src=\"/sessions/{id}/map.png\" \
             alt=\"labelled map of the session\"><h2>Timeline</h2>{}<p class=\"note\">Share of \
             each frame's points per label (dynamic drawn ten times taller).</p>{}",
            share_bar(&s.label_shares),
            legend(),
            timeline_svg(frames)
        );
    }
    if !models.is_empty() {
        b += "<h2>Predictions</h2><ul>";
        for m in models {
            let _ = write!(
                b,
                "<li><a href=\"/predictions/{m}/{id}\">model <code>{m}</code> on this \
                 session</a></li>",
                m = esc(m)
            );
        }
        b += "</ul>";
    }
    page(&format!("Session {}", short(&s.session_id)), &b)
}

fn num(v: Option<f64>) -> String {
    v.map_or("–".into(), |v| format!("{v:.2}"))
}

pub fn models(
    models: &[ModelEntry],
    aliases: &BTreeMap<String, String>,
    history: &[serde_json::Value],
) -> String {
    let mut b = String::new();
    if !aliases.is_empty() {
        b += "<p>";
        for (a, m) in aliases {
            let _ = write!(
                b,
                "<span class=\"alias\">{} → <code>{}</code></span> ",
                esc(a),
                esc(m)
            );
        }
        b += "</p>";
    }
    b += "<table id=\"models\"><thead><tr><th>model</th><th>aliases</th><th class=\"n\">epochs\
          </th><th class=\"n\">validation AP_tot</th><th class=\"n\">eval AP_tot</th>\
          <th>parent</th><th>code</th><th></th></tr></thead><tbody>";
    for m in models {
        let id = esc(&m.id);
        let _ = write!(
            b,
            "<tr><td><code>{id}</code></td><td>{al}</td><td class=\"n\">{ep}</td>\
             <td class=\"n\">{va}</td><td class=\"n\">{ev}</td><td>{pa}</td><td>{code}</td>\
             <td><a href=\"/lineage/{id}\">lineage</a> · <a href=\"/reports/{id}\">report</a>\
             </td></tr>",
            al = esc(&m.aliases.join(", ")),
            ep = m.epochs_done,
            va = num(m.val_ap_tot),
            ev = num(m.eval_ap_tot),
            pa = esc(m.parent.as_deref().unwrap_or("")),
            code = esc(m.code_version.as_deref().unwrap_or("")),
        );
    }
    b += "</tbody></table>";
    if models.is_empty() {
        b += "<p>No model yet: <code>sogm run pipelines/default.toml</code> trains one.</p>";
    }
    if !history.is_empty() {
        b += "<h2>Promotions</h2><ul>";
        for h in history.iter().rev().take(20) {
            let _ = write!(b, "<li><code>{}</code></li>", esc(&h.to_string()));
        }
        b += "</ul>";
    }
    page("Models", &b)
}

/// The lineage as SVG, laid out as `sogm lineage --png` draws it (`Lineage::placement`), with
/// empty columns squeezed out: runs as boxes, artifacts as rounded labels, edges from inputs
/// to runs and from runs to outputs.
fn lineage_svg(g: &Lineage) -> String {
    let placed = g.placement();
    let arts = placed.artifacts;
    let rows: BTreeMap<usize, Vec<String>> = placed.rows.into_values().enumerate().collect();
    let (cw, rh, bw, bh) = (200.0, 44.0, 176.0, 30.0);
    let mut pos: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    for (c, names) in &rows {
        for (i, n) in names.iter().enumerate() {
            pos.insert(n.clone(), (*c as f64 * cw + 8.0, i as f64 * rh + 8.0));
        }
    }
    let tallest = rows.values().map(Vec::len).max().unwrap_or(1);
    let (w, h) = (rows.len() as f64 * cw + 16.0, tallest as f64 * rh + 16.0);
    let mut s = format!(
        "<svg id=\"lineage\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" role=\"img\" \
         aria-label=\"lineage graph\"><g stroke=\"#888\" fill=\"none\">"
    );
    let edge = |a: &str, b: &str, s: &mut String| {
        if let (Some(p), Some(q)) = (pos.get(a), pos.get(b)) {
            let _ = write!(
                s,
                "<path d=\"M{:.0} {:.0} C{:.0} {:.0} {:.0} {:.0} {:.0} {:.0}\"/>",
                p.0 + bw,
                p.1 + bh / 2.0,
                p.0 + bw + 20.0,
                p.1 + bh / 2.0,
                q.0 - 20.0,
                q.1 + bh / 2.0,
                q.0,
                q.1 + bh / 2.0
            );
        }
    };
    for (a, r) in &g.edges {
        edge(a, r, &mut s);
    }
    for r in &g.runs {
        for (k, v) in &r.outputs {
            edge(&r.run_id, &format!("{k}@{v}"), &mut s);
        }
    }
    s += "</g>";
    for r in &g.runs {
        let (x, y) = pos[&r.run_id];
        let _ = write!(
            s,
            "<g class=\"run\"><rect x=\"{x}\" y=\"{y}\" width=\"{bw}\" height=\"{bh}\" rx=\"2\"/>\
             <text x=\"{tx}\" y=\"{ty}\">{st} {k}</text><title>{id}</title></g>",
            tx = x + 6.0,
            ty = y + 19.0,
            st = esc(&r.stage),
            k = esc(&r.key[..r.key.len().min(8)]),
            id = esc(&r.run_id)
        );
    }
    for (a, _) in &arts {
        let (x, y) = pos[a];
        let label: String = a.chars().take(26).collect();
        let _ = write!(
            s,
            "<g class=\"artifact\"><rect x=\"{x}\" y=\"{y}\" width=\"{bw}\" height=\"{bh}\" \
             rx=\"14\"/><text x=\"{tx}\" y=\"{ty}\">{l}</text><title>{a}</title></g>",
            tx = x + 10.0,
            ty = y + 19.0,
            l = esc(&label),
            a = esc(a)
        );
    }
    s + "</svg>"
}

pub fn lineage(target: &str, g: &Lineage) -> String {
    let mut b = format!(
        "<p>What made <code>{}</code>: {} runs. Boxes are stage runs, rounded labels the table \
         versions and models they read and wrote.</p><div class=\"scroll\">{}</div>",
        esc(target),
        g.runs.len(),
        lineage_svg(g)
    );
    b += "<table id=\"runs\"><thead><tr><th>run</th><th>stage</th><th>key</th><th>code</th>\
          <th>read</th><th>wrote</th></tr></thead><tbody>";
    for r in &g.runs {
        let pairs = |m: &BTreeMap<String, String>| {
            m.iter()
                .map(|(k, v)| esc(&format!("{k}@{v}")))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = write!(
            b,
            "<tr><td><code>{}</code></td><td>{}</td><td><code>{}</code></td><td>{}</td>\
             <td class=\"small\">{}</td><td class=\"small\">{}</td></tr>",
            esc(&r.run_id),
            esc(&r.stage),
            esc(&r.key[..r.key.len().min(12)]),
            esc(&r.code_version),
            pairs(&r.inputs),
            pairs(&r.outputs)
        );
    }
    b += "</tbody></table>";
    page(&format!("Lineage of {target}"), &b)
}

pub fn reports(dirs: &[ReportDir]) -> String {
    let mut b = String::from(
        "<table id=\"reports\"><thead><tr><th>report</th><th class=\"n\">\
                              plots</th><th>files</th></tr></thead><tbody>",
    );
    for r in dirs {
        let n = esc(&r.name);
        let _ = write!(
            b,
            "<tr><td><a href=\"/reports/{n}\"><code>{n}</code></a></td><td class=\"n\">{}</td>\
             <td class=\"small\">{}</td></tr>",
            r.pngs.len(),
            esc(&r.files.join(" "))
        );
    }
    b += "</tbody></table>";
    if dirs.is_empty() {
        b += "<p>No report yet: the main job writes one per model.</p>";
    }
    page("Reports", &b)
}

pub fn report(r: &ReportDir, markdown: &str) -> String {
    let n = esc(&r.name);
    let mut b = String::new();
    if r.has_html {
        let _ = write!(
            b,
            "<p><a href=\"/reports/{n}/report.html\">The report as written</a> · \
             <a href=\"/lineage/{n}\">lineage</a></p>"
        );
    }
    // The first paragraph of the Markdown says what was scored on what.
    if let Some(p) = markdown
        .split("\n\n")
        .find(|p| !p.trim().is_empty() && !p.starts_with('#'))
    {
        let _ = write!(b, "<p class=\"note\">{}</p>", esc(p.trim()));
    }
    b += "<div class=\"plots\">";
    for png in &r.pngs {
        let _ = write!(
            b,
            "<figure><img src=\"/reports/{n}/{f}\" alt=\"{f}\"><figcaption>{f}</figcaption>\
             </figure>",
            f = esc(png)
        );
    }
    b += "</div>";
    page(&format!("Report {}", r.name), &b)
}

pub fn predictions(model: &str, session: &str, times: &[f64]) -> String {
    let base = format!("/predictions/{}/{}/", esc(model), esc(session));
    let stamps: Vec<String> = times.iter().map(|t| format!("{t:.2}")).collect();
    let b = if times.is_empty() {
        "<p>No frame of this session has a full horizon to predict.</p>".to_string()
    } else {
        format!(
            "<p>Model <code>{m}</code> on session <code>{s}</code>: {n} frames with a full \
             horizon. Left: the future steps merged, predicted probability in red, the true \
             future as dots from cyan (now) to green (3 s); right: the layer 2.5 s ahead with \
             the true contour in black; static cells grey.</p>\
             <p><input id=\"scrub\" type=\"range\" min=\"0\" max=\"{max}\" value=\"{mid}\" \
             data-base=\"{base}\" data-times=\"{st}\" aria-label=\"frame\"> \
             <span id=\"stamp\">t = {t0} s</span></p>\
             <img id=\"frame\" class=\"panel\" src=\"{base}{mid}\" alt=\"prediction and truth\">",
            m = esc(model),
            s = esc(short(session)),
            n = times.len(),
            max = times.len() - 1,
            st = stamps.join(","),
            // It opens on the middle frame, as the report's panels do.
            mid = times.len() / 2,
            t0 = stamps[times.len() / 2],
        )
    };
    page("Predictions", &b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_escaped() {
        let row = SessionRow {
            session_id: "ab".into(),
            source_path: "<script>alert(1)</script>".into(),
            status: "clean".into(),
            format: "mcap".into(),
            frames: 1,
            points: 2,
            duration_s: 0.1,
            label_shares: BTreeMap::new(),
        };
        let html = sessions(&[row]);
        assert!(!html.contains("<script>alert"));
        assert!(html.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
    }
}
