//! `sogm serve` in a real browser: headless Chromium (Debian's package, installed by the test
//! command) loads every kind of page against a warehouse a small pipeline built, and the test
//! reads the rendered DOM; raw requests check what the server refuses and that it writes
//! nothing.

use crate::util::{self, sogm, spawn_sogm};
use serde_json::Value;
use std::io::{BufRead, Read, Write};
use std::path::Path;

/// Every file of a warehouse with its size and modification time.
fn listing(dir: &Path) -> Vec<(String, u64, std::time::SystemTime)> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).expect("read dir").flatten() {
            let p = e.path();
            let m = e.metadata().expect("metadata");
            if m.is_dir() {
                todo.push(p);
            } else {
                out.push((
                    p.display().to_string(),
                    m.len(),
                    m.modified().expect("mtime"),
                ));
            }
        }
    }
    out.sort();
    out
}

/// A GET with a path sent exactly as given (a browser or curl would normalise dots): the
/// status code and the body.
fn raw_get(addr: &str, path: &str) -> (u16, Vec<u8>) {
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .expect("send");
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).expect("read");
    let text = String::from_utf8_lossy(&buf);
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .map(|i| buf[i + 4..].to_vec())
        .unwrap_or_default();
    (code, body)
}

struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_dashboard_renders_every_page_in_chromium_and_serves_nothing_outside_the_warehouse() {
    let dir = tempfile::tempdir().expect("tmp");
    let wh = dir.path().join("wh");
    let pipeline = dir.path().join("p.toml");
    let world = util::repo().join("pipelines/worlds/office.toml");
    std::fs::write(
        &pipeline,
        format!(
            "name = \"t\"\nlogs = {:?}\n[simulate]\nworld = {:?}\nscenario = \"mixed\"\nactors = 10\n\
             duration_s = 7.0\nseed = 3\nsessions = 2\n[train]\nepochs = 1\nsteps_per_epoch = 1\n\
             batch = 1\nbatch_points = 0\nseed = 1\n",
            dir.path().join("logs"),
            world
        ),
    )
    .expect("pipeline");
    sogm(&wh, &["run", pipeline.to_str().expect("utf8")]);
    let sessions = sogm(&wh, &["sessions"]);
    let session = sessions[0]["session_id"]
        .as_str()
        .expect("session")
        .to_string();
    let models = sogm(&wh, &["models"]);
    let model = models
        .as_array()
        .and_then(|m| m.first())
        .and_then(|m| m["id"].as_str())
        .expect("a model")
        .to_string();
    let before = listing(&wh);

    // A mistyped warehouse is refused, and not created.
    let missing = dir.path().join("no-such-warehouse");
    let (code, _, err) = util::sogm_status(&missing, &["serve", "--port", "0"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no warehouse at"), "{err}");
    assert!(!missing.exists(), "nothing was created");

    let mut child = spawn_sogm(&wh, &["serve", "--port", "0"]);
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the url line");
    let server = Server(child);
    let url: Value = serde_json::from_str(&line).expect("json url");
    let url = url["url"].as_str().expect("url").to_string();
    let addr = url.trim_start_matches("http://").to_string();
    assert!(
        addr.starts_with("127.0.0.1:"),
        "binds loopback by default: {addr}"
    );

    // Paths that climb out of the warehouse are refused, however they are spelt.
    for path in [
        "/reports/..%2F..%2F..%2Fetc/passwd",
        "/reports/x/..%2F..%2F..%2F..%2Fetc%2Fpasswd",
        "/reports/../../etc/passwd",
        "/lineage/..%2F..",
        "/predictions/..%2Fmodels/abc",
    ] {
        let (code, body) = raw_get(&addr, path);
        assert!(
            code == 403 || code == 404,
            "{path}: {code} {}",
            String::from_utf8_lossy(&body)
        );
        assert!(!String::from_utf8_lossy(&body).contains("root:"), "{path}");
    }
    // Nothing but GET.
    let (code, _) = {
        let mut s = std::net::TcpStream::connect(&addr).expect("connect");
        write!(
            s,
            "POST / HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        .expect("send");
        let mut buf = String::new();
        s.read_to_string(&mut buf).expect("read");
        (buf.split_whitespace().nth(1).unwrap_or("").to_string(), buf)
    };
    assert_eq!(code, "405", "a POST is not allowed");
    // The session's export link gives an MCAP file.
    let (code, body) = raw_get(&addr, &format!("/sessions/{session}/export.mcap"));
    assert_eq!(code, 200);
    assert!(body.starts_with(b"\x89MCAP0\r\n"), "an MCAP file");

    let pages = [
        "/".to_string(),
        format!("/sessions/{session}"),
        "/models".to_string(),
        format!("/lineage/{model}"),
        "/reports".to_string(),
        format!("/reports/{model}"),
        format!("/predictions/{model}/{session}"),
    ];
    let shots = std::env::var("SOGM_SCREENSHOTS").unwrap_or_else(|_| "-".into());
    let out = std::process::Command::new("node")
        .arg(util::repo().join("tests/node/dashboard.mjs"))
        .arg(&url)
        .arg(&shots)
        .args(&pages)
        .output()
        .expect("node (the test command installs tests/node and Debian's chromium)");
    assert!(
        out.status.success(),
        "dashboard.mjs: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let results: Vec<Value> = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(results.len(), pages.len());
    let by_path = |p: &str| {
        results
            .iter()
            .find(|r| r["path"] == p)
            .unwrap_or_else(|| panic!("{p} was loaded"))
    };
    for r in &results {
        let p = &r["path"];
        assert_eq!(r["status"], 200, "{p}");
        assert_eq!(r["ready"], true, "{p}: the script ran");
        assert_eq!(
            r["errors"],
            serde_json::json!([]),
            "{p}: no JavaScript error"
        );
        assert_eq!(
            r["failed"],
            serde_json::json!([]),
            "{p}: every request answered"
        );
        for img in r["images"].as_array().expect("images") {
            assert!(
                img["width"].as_u64().unwrap_or(0) > 0,
                "{p}: image {} decoded",
                img["src"]
            );
        }
    }
    let index = by_path("/");
    assert_eq!(index["rows"]["sessions"], 2, "both sessions listed");
    assert_eq!(
        index["rows_filtered_out"], 0,
        "the filter hides what does not match"
    );
    assert_eq!(index["rows_after_clear"], 2);
    let page = by_path(&pages[1]);
    assert_eq!(page["images"].as_array().map(Vec::len), Some(1), "the map");
    assert!(
        page["svg"]["timeline"].as_u64().unwrap_or(0) > 10,
        "a timeline"
    );
    assert!(by_path("/models")["rows"]["models"].as_u64().unwrap_or(0) >= 1);
    let lineage = by_path(&pages[3]);
    assert!(
        lineage["rows"]["runs"].as_u64().unwrap_or(0) >= 5,
        "{lineage}"
    );
    assert!(lineage["svg"]["lineage"].as_u64().unwrap_or(0) >= 10);
    assert!(by_path("/reports")["rows"]["reports"].as_u64().unwrap_or(0) >= 1);
    assert!(
        by_path(&pages[5])["images"].as_array().map_or(0, Vec::len) >= 3,
        "the report's plots"
    );
    let pred = by_path(&pages[6]);
    let scrubbed = &pred["scrubbed"];
    assert!(scrubbed["width"].as_u64().unwrap_or(0) > 0, "{pred}");
    let last = pred["scrub_max"].as_str().expect("slider max");
    assert!(last.parse::<u32>().unwrap_or(0) > 0, "{pred}");
    assert!(
        scrubbed["src"]
            .as_str()
            .unwrap_or("")
            .ends_with(&format!("/{last}")),
        "the slider moved the picture to the last frame: {pred}"
    );
    drop(server);
    assert_eq!(
        listing(&wh),
        before,
        "serving wrote nothing into the warehouse"
    );
}
