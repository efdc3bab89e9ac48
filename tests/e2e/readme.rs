//! The README's shell examples, run as written: every fenced `sh` block, in order, from the
//! repository root, with this build's `vla-serve` on `PATH` (what `cargo install --path
//! crates/vla-serve` gives) and a demo server behind the addresses they name. A block that must
//! not run says why in a `<!-- readme-test: … -->` line right above it, so a new example cannot
//! drift unnoticed: it runs unless someone writes down why not.

mod common;

use std::path::Path;

use common::{bounded, repo_root, Server, BIN};
use serde_json::Value;

/// One fenced `sh` block and the marker above it, if any.
struct Block {
    marker: Option<String>,
    script: String,
    line: usize,
}

fn blocks(markdown: &str) -> Vec<Block> {
    let mut out = Vec::new();
    let (mut marker, mut body, mut start): (Option<String>, Option<String>, usize) = (None, None, 0);
    for (i, line) in markdown.lines().enumerate() {
        match (&mut body, line.trim_start()) {
            (Some(b), "```") => {
                out.push(Block { marker: marker.take(), script: std::mem::take(b), line: start });
                body = None;
            }
            (Some(b), _) => {
                b.push_str(line);
                b.push('\n');
            }
            (None, "```sh") => (body, start) = (Some(String::new()), i + 1),
            (None, l) if l.starts_with("<!-- readme-test:") => marker = Some(l.to_string()),
            (None, "") => {}
            (None, _) => marker = None,
        }
    }
    assert!(body.is_none(), "the sh block at line {start} is never closed");
    out
}

/// What the README says a block prints, checked on its output.
fn check(block: &Block, stdout: &str, tmp: &Path) {
    let json = || -> Value { serde_json::from_str(stdout).unwrap_or_else(|e| panic!("README line {}: not JSON ({e}): {stdout}", block.line)) };
    let rows = |v: &Value| v["actions"].as_array().map(|a| (a.len(), a[0].as_array().map_or(0, Vec::len)));
    let s = &block.script;
    if s.contains("curl -s localhost:8000/v1/predict") {
        let v = json();
        assert_eq!(v["shape"], serde_json::json!([8, 7]), "{v}");
        let layers = v["trace"]["layers"].as_array().expect("trace");
        assert!(layers.iter().all(|l| l.get("triggered").is_some() && l.get("injected").is_some()), "{v}");
    } else if s.contains("--out /tmp/pi0") {
        assert_eq!(rows(&json()), Some((50, 7)));
    } else if s.contains("--out /tmp/oft") || s.contains("predict --server") {
        assert_eq!(rows(&json()), Some((8, 7)));
    } else if s.contains("--plot /tmp/oft-trace.svg") {
        let svg = std::fs::read_to_string(tmp.join("oft-trace.svg")).expect("the trace example writes its SVG");
        assert!(svg.starts_with("<svg") || svg.contains("<svg "), "{svg}");
    }
}

#[tokio::test]
async fn every_readme_shell_example_runs_as_written() {
    bounded(async {
        let readme = std::fs::read_to_string(repo_root().join("README.md")).unwrap();
        let blocks = blocks(&readme);
        assert!(blocks.len() >= 6, "found only {} sh blocks", blocks.len());
        let server = Server::demo().ready().await;
        let tmp = tempfile::tempdir().unwrap();
        let bin_dir = Path::new(BIN).parent().unwrap().to_path_buf();
        let path = std::env::join_paths(std::iter::once(bin_dir).chain(std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()))).unwrap();
        let (rest, grpc) = (server.rest.trim_start_matches("http://").to_string(), server.grpc.trim_start_matches("http://").to_string());
        let mut ran = 0;
        for b in &blocks {
            match b.marker.as_deref() {
                Some(m) if m.contains("readme-test: skip") => {
                    let reason = m.split_once('(').and_then(|(_, r)| r.rsplit_once(')')).map_or("no reason given", |(r, _)| r);
                    assert_ne!(reason, "no reason given", "README line {}: a skipped block says why", b.line);
                    if !m.contains("setup commands") {
                        vla_testkit::skip(&format!("README example at line {}", b.line), reason, vla_testkit::Missing::Environment);
                    }
                    continue;
                }
                Some(m) => panic!("README line {}: unknown marker {m}", b.line),
                None => {}
            }
            // Outputs go to a private folder; addresses go to this test's server.
            let script = b
                .script
                .replace("/tmp/", &format!("{}/", tmp.path().display()))
                .replace("localhost:8000", &rest)
                .replace("127.0.0.1:8000", &rest)
                .replace("127.0.0.1:50051", &grpc);
            let out = tokio::process::Command::new("bash")
                .args(["-euo", "pipefail", "-c", &script])
                .current_dir(repo_root())
                .env("PATH", &path)
                .env("RUST_LOG", "error")
                .output()
                .await
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(out.status.success(), "README line {} failed:\n{}\nstderr: {}", b.line, b.script, String::from_utf8_lossy(&out.stderr));
            check(b, &stdout, tmp.path());
            ran += 1;
        }
        assert!(ran >= 5, "ran only {ran} blocks");
    })
    .await
}

#[test]
fn blocks_keep_their_markers_and_line_numbers() {
    let md =
        "text\n<!-- readme-test: skip (slow) -->\n\n```sh\necho a\n```\nprose\n```sh\necho b\n```\n<!-- readme-test: skip (x) -->\nprose\n```sh\necho c\n```\n";
    let b = blocks(md);
    assert_eq!(b.len(), 3);
    assert_eq!((b[0].marker.as_deref(), b[0].script.as_str(), b[0].line), (Some("<!-- readme-test: skip (slow) -->"), "echo a\n", 4));
    assert_eq!((b[1].marker.as_deref(), b[1].script.as_str()), (None, "echo b\n"));
    assert_eq!(b[2].marker, None, "a marker applies only to the block right below it");
}
