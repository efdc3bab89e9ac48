//! The load test as a test, at a size CI affords: `vla-bench load` against a spawned
//! `vla-serve` demo server. With room in the queue every call is answered; with a queue smaller than the
//! load the excess is refused with RESOURCE_EXHAUSTED at once, and the run still ends.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

/// The `vla-serve` binary beside this package's `vla-bench`: `cargo test --workspace` builds
/// it for vla-serve's own tests; a run of this package alone builds it here.
fn server_bin() -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_vla-bench")).with_file_name("vla-serve");
    if !bin.is_file() {
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
        let ok = Command::new(env!("CARGO")).args(["build", "-p", "vla-serve", "--bin", "vla-serve"]).current_dir(root).status().unwrap();
        assert!(ok.success(), "building vla-serve for the load test failed");
    }
    bin
}

fn bench_load(args: &[&str]) -> Value {
    let cache = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vla-bench"))
        .args(["load", "--timeout-s", "300", "--server-bin"])
        .arg(server_bin())
        .args(args)
        .env("XDG_CACHE_HOME", cache.path())
        .env_remove("VLA_SERVE_CONFIG")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or_default().to_string();
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

#[test]
fn concurrent_clients_within_the_queue_get_every_answer() {
    let v = bench_load(&["--clients", "4", "--requests", "6"]);
    assert_eq!(v["total"], 24, "{v}");
    assert_eq!(v["errors"], 0, "{v}");
    assert_eq!(v["codes"]["ok"], 24, "{v}");
    assert!(v["ok_ms"]["p99"].as_f64().unwrap() >= v["ok_ms"]["p50"].as_f64().unwrap(), "{v}");
}

#[test]
fn a_queue_smaller_than_the_load_refuses_the_excess_promptly() {
    // One computing, one waiting: 8 concurrent clients overflow it on most calls.
    let v = bench_load(&["--clients", "8", "--requests", "4", "--queue-depth", "1", "--max-batch", "1", "--batch-wait-ms", "0"]);
    assert_eq!(v["total"], 32, "{v}");
    let codes = v["codes"].as_object().unwrap();
    assert!(codes.keys().all(|k| k == "ok" || k == "ResourceExhausted"), "only answers or RESOURCE_EXHAUSTED: {v}");
    assert!(codes.get("ok").and_then(Value::as_u64).unwrap_or(0) > 0, "{v}");
    assert!(codes.get("ResourceExhausted").and_then(Value::as_u64).unwrap_or(0) > 0, "{v}");
    // Refusals do not wait for compute: each is answered long before a forward would finish.
    let refused_max = v["refused_ms"]["max"].as_f64().unwrap();
    assert!(refused_max < 2000.0, "a refusal took {refused_max} ms: {v}");
}
