//! The layout of `src/`: the top-level modules form a DAG (docs/architecture.md), so that
//! a newcomer can read the layers bottom up and a stage can be used without what sits above it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("src").flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(rust_files(&p));
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    out
}

/// Source without comments, string and char literals (each string becomes `""`), then
/// without `#[cfg(test)] mod name { ... }` blocks: what the shipped code names.
fn shipped_code(text: &str) -> String {
    let b = text.as_bytes();
    let ident_byte = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
    let (mut out, mut i) = (String::with_capacity(text.len()), 0);
    while i < b.len() {
        let rest = &text[i..];
        let after_ident = i > 0 && ident_byte(b[i - 1]);
        if rest.starts_with("//") {
            i += rest.find('\n').unwrap_or(rest.len());
        } else if rest.starts_with("/*") {
            i += rest.find("*/").map_or(rest.len(), |k| k + 2);
        } else if !after_ident
            && (rest.starts_with("r\"") || rest.starts_with("r#") || rest.starts_with("br"))
        {
            // Raw strings: r"..", r#".."#, br"..": the closing quote carries as many hashes.
            let skip = usize::from(rest.starts_with('b')) + 1;
            let hashes = rest[skip..].bytes().take_while(|&c| c == b'#').count();
            if rest.as_bytes().get(skip + hashes) == Some(&b'"') {
                let close = format!("\"{}", "#".repeat(hashes));
                let body = skip + hashes + 1;
                i += rest[body..]
                    .find(&close)
                    .map_or(rest.len(), |k| body + k + close.len());
                out.push_str("\"\"");
            } else {
                out.push_str(&rest[..skip]);
                i += skip;
            }
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            out.push_str("\"\"");
            i = (j + 1).min(b.len());
        } else if b[i] == b'\'' {
            // A char literal ('x', '\'', '\u{..}') or a lifetime ('a).
            let lit = if rest[1..].starts_with('\\') {
                rest.get(3..).and_then(|r| r.find('\'')).map(|k| k + 4)
            } else {
                let c = rest[1..].chars().next().map_or(0, char::len_utf8);
                (rest.as_bytes().get(1 + c) == Some(&b'\'')).then_some(c + 2)
            };
            match lit {
                Some(n) => {
                    out.push_str("' '");
                    i += n;
                }
                None => {
                    out.push('\'');
                    i += 1;
                }
            }
        } else {
            let c = rest.chars().next().expect("char");
            out.push(c);
            i += c.len_utf8();
        }
    }
    // Test modules, on text whose braces are all code.
    let (mut kept, mut k) = (String::with_capacity(out.len()), 0);
    while let Some(at) = out[k..].find("#[cfg(test)]").map(|a| a + k) {
        kept.push_str(&out[k..at]);
        let after = &out[at + 12..];
        let t = after.trim_start();
        let t = t
            .strip_prefix("pub(crate) ")
            .or_else(|| t.strip_prefix("pub "))
            .unwrap_or(t);
        let block = t.strip_prefix("mod ").and_then(|m| {
            let name = ident(m.trim_start());
            let tail = m.trim_start()[name.len()..].trim_start();
            tail.starts_with('{').then(|| out.len() - tail.len())
        });
        match block {
            Some(open) => {
                let (mut depth, mut j) = (1, open + 1);
                let ob = out.as_bytes();
                while j < ob.len() && depth > 0 {
                    depth += match ob[j] {
                        b'{' => 1,
                        b'}' => -1,
                        _ => 0,
                    };
                    j += 1;
                }
                k = j;
            }
            None => {
                kept.push_str("#[cfg(test)]");
                k = at + 12;
            }
        }
    }
    kept.push_str(&out[k..]);
    kept
}

fn ident(s: &str) -> &str {
    let end = s
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(s.len());
    &s[..end]
}

/// The top-level modules `code` names through `crate::`.
fn named_modules(code: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_') {
            continue;
        }
        let rest = &code[at + 7..];
        if let Some(group) = rest.strip_prefix('{') {
            // `use crate::{a, b::c, d::{e, f}}`: the names at the group's first level.
            let mut depth = 0;
            let mut start = true;
            for (k, ch) in group.char_indices() {
                match ch {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => start = true,
                    c if start && (c.is_ascii_alphabetic() || c == '_') && depth == 0 => {
                        out.insert(ident(&group[k..]).to_string());
                        start = false;
                    }
                    _ => {}
                }
            }
        } else {
            out.insert(ident(rest).to_string());
        }
    }
    out
}

#[test]
fn the_top_level_modules_of_src_form_no_cycle() {
    let src = crate::util::repo().join("src");
    let module_of = |p: &Path| -> String {
        let rel = p.strip_prefix(&src).expect("under src");
        let first = rel.components().next().expect("component");
        let name = first.as_os_str().to_string_lossy();
        name.trim_end_matches(".rs").to_string()
    };
    let files = rust_files(&src);
    let modules: BTreeSet<String> = files
        .iter()
        .map(|p| module_of(p))
        .filter(|m| m != "lib" && m != "main")
        .collect();
    assert!(
        modules.contains("warehouse") && modules.contains("pipeline"),
        "{modules:?}"
    );
    let mut edges: BTreeMap<String, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
    for f in &files {
        let from = module_of(f);
        let code = shipped_code(&std::fs::read_to_string(f).expect("read"));
        for to in named_modules(&code) {
            if to != from && modules.contains(&to) {
                let at = f.strip_prefix(&src).expect("src").display().to_string();
                edges
                    .entry(from.clone())
                    .or_default()
                    .entry(to)
                    .or_default()
                    .insert(at);
            }
        }
    }
    // A depth-first search that reports the first cycle with the files of each edge.
    fn visit(
        m: &str,
        edges: &BTreeMap<String, BTreeMap<String, BTreeSet<String>>>,
        state: &mut BTreeMap<String, u8>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(m.to_string(), 1);
        path.push(m.to_string());
        let next: Vec<String> = edges
            .get(m)
            .map(|e| e.keys().cloned().collect())
            .unwrap_or_default();
        for to in next {
            match state.get(&to).copied().unwrap_or(0) {
                1 => {
                    let from = path.iter().position(|p| *p == to).expect("on the path");
                    let mut cycle = path[from..].to_vec();
                    cycle.push(to);
                    return Some(cycle);
                }
                0 => {
                    if let Some(c) = visit(&to, edges, state, path) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        path.pop();
        state.insert(m.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in &modules {
        if state.get(m).copied().unwrap_or(0) == 0 {
            if let Some(cycle) = visit(m, &edges, &mut state, &mut Vec::new()) {
                let why: Vec<String> = cycle
                    .windows(2)
                    .map(|w| format!("{} -> {} ({:?})", w[0], w[1], edges[&w[0]][&w[1]]))
                    .collect();
                panic!("top-level modules in a cycle: {}", why.join("; "));
            }
        }
    }
    // The layers the architecture doc draws: the warehouse knows no stage, no stage knows the
    // engine or the command line.
    for (from, to) in [
        ("warehouse", "pipeline"),
        ("warehouse", "train"),
        ("warehouse", "model"),
        ("warehouse", "eval"),
        ("model", "train"),
        ("model", "eval"),
        ("sogm", "model"),
        ("train", "pipeline"),
        ("train", "cli"),
        ("pipeline", "cli"),
        ("bench", "cli"),
        ("serve", "cli"),
    ] {
        assert!(
            !edges.get(from).is_some_and(|e| e.contains_key(to)),
            "{from} must not use {to}: {:?}",
            edges[from][to]
        );
    }
    // The command line is arguments, one library call and rendering: what grows there is logic
    // that belongs to a stage.
    let cli_lines: usize = rust_files(&src.join("cli"))
        .iter()
        .map(|f| {
            shipped_code(&std::fs::read_to_string(f).expect("read"))
                .matches('\n')
                .count()
        })
        .sum();
    assert!(
        cli_lines < 2000,
        "src/cli/ holds {cli_lines} lines of non-test code"
    );
    // One noun a file, said in its module doc: a file past 700 lines of code holds several.
    for f in rust_files(&src) {
        let text = std::fs::read_to_string(&f).expect("read");
        assert!(text.starts_with("//!"), "{} has no module doc", f.display());
        let lines = shipped_code(&text).matches('\n').count();
        assert!(lines <= 700, "{} holds {lines} lines of code", f.display());
    }
    // Geometry is the bottom layer: it uses nothing of the crate.
    assert!(
        edges.get("geom").is_none_or(|e| e.is_empty()),
        "geom must use no other module: {:?}",
        edges.get("geom")
    );
    // After annotation, frames are read through `session` with the recorded poses: no stage
    // downstream depends on the SLAM settings (they would key it for nothing).
    for m in [
        "session", "sogm", "train", "model", "track", "risk", "export", "serve",
    ] {
        for f in rust_files(&src.join(m)) {
            let code = shipped_code(&std::fs::read_to_string(&f).expect("read"));
            assert!(
                !code.contains("SlamConfig"),
                "{} names SlamConfig: frames after annotation come from `session`",
                f.display()
            );
        }
    }
}

#[test]
fn the_scanner_sees_grouped_and_plain_paths_and_skips_tests_and_comments() {
    let code = shipped_code(
        "use crate::{a, b::c, d::{e, f}};\nfn x() { crate::g::h(); }\n// crate::i\nconst S: &str = \"crate::j\";\n\
         /* crate::l */ const R: &str = r#\"\"crate::m\"#; const Q: char = '\"'; const E: char = '\\''; fn y<'a>(_: &'a str) { my_crate::n(); crate::o(); }\n\
         #[cfg(test)]\nmod tests { const B: char = '}'; use crate::k; }\nfn z() { crate::p(); }\n",
    );
    let names: Vec<String> = named_modules(&code).into_iter().collect();
    assert_eq!(names, ["a", "b", "d", "g", "o", "p"]);
}
