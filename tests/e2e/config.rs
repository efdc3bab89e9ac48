//! Start-up from configs: every shipped config checks, bad ones fail naming file, key and
//! reason, and the zero-argument demo start.

mod common;

use std::process::Command;

use common::*;

fn check(path: &std::path::Path) -> std::process::Output {
    Command::new(BIN).args(["serve", "--check", "--config"]).arg(path).env_remove("VLA_SERVE_CONFIG").output().unwrap()
}

#[test]
fn every_shipped_config_checks() {
    let dir = repo_root().join("configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let out = check(&path);
        assert!(out.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
        n += 1;
    }
    assert!(n >= 12, "only {n} configs");
}

#[test]
fn a_bad_config_fails_at_start_naming_file_key_and_reason() {
    let cases = [
        ("[[models]]\nname = \"a\"\ncheckpoint = \"x\"\n[models.uaor]\ngamma = 1.5\n", "models[0].uaor.gamma", "[0, 1]"),
        ("[[models]]\nname = \"a\"\ncheckpoint = \"x\"\ngamma = 0.5\n", "models[0]", "unknown field `gamma`"),
        ("[limits]\nqueue_depht = 3\n[[models]]\nname = \"a\"\ncheckpoint = \"x\"\n", "limits", "unknown field `queue_depht`"),
        ("[server]\nrest_addr = \"localhost\"\n[[models]]\nname = \"a\"\ncheckpoint = \"x\"\n", "server.rest_addr", "invalid socket address"),
        ("[[models]]\nname = \"a\"\ncheckpoint = \"x\"\ndtype = \"f64\"\n", "models[0].dtype", "unknown variant `f64`"),
    ];
    for (toml, key, reason) in cases {
        let f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
        std::fs::write(f.path(), toml).unwrap();
        let out = Command::new(BIN).args(["serve", "--config"]).arg(f.path()).env_remove("VLA_SERVE_CONFIG").output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{toml}");
        let file = f.path().display().to_string();
        assert!(err.contains(&file) && err.contains(key) && err.contains(reason), "want {file}, {key}, {reason} in: {err}");
    }
}

#[tokio::test]
async fn plain_serve_starts_the_demo_on_the_default_ports() {
    let free = |port| std::net::TcpListener::bind(("127.0.0.1", port)).is_ok();
    if !free(8000) || !free(50051) {
        vla_testkit::skip("serve on the default ports", "127.0.0.1:8000 or :50051 is taken", vla_testkit::Missing::Environment);
        return;
    }
    bounded(async {
        let cache = tempfile::tempdir().unwrap();
        let mut child = tokio::process::Command::new(BIN)
            .arg("serve")
            .env("XDG_CACHE_HOME", cache.path())
            .env_remove("VLA_SERVE_CONFIG")
            .env_remove("VLA_SERVE_REST_ADDR")
            .env_remove("VLA_SERVE_GRPC_ADDR")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .unwrap();
        let started = std::time::Instant::now();
        let c = reqwest::Client::new();
        let mut ready = false;
        while started.elapsed() < std::time::Duration::from_secs(30) && !ready {
            ready = c.get("http://127.0.0.1:8000/readyz").send().await.is_ok_and(|r| r.status() == 200);
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        assert!(ready, "the demo was not ready on 127.0.0.1:8000 within 30 s");
        assert!(started.elapsed() < std::time::Duration::from_secs(10), "ready in {:?}, not seconds", started.elapsed());
        let (status, v) = post(&c, "http://127.0.0.1:8000/v1/predict", &predict_body()).await;
        assert_eq!((status, &v["shape"]), (200, &serde_json::json!([8, 7])));
        let _ = child.kill().await;
        let out = child.wait_with_output().await.unwrap();
        let log = String::from_utf8_lossy(&out.stderr);
        assert!(log.contains("meaningless"), "{log}");
    })
    .await
}

/// `VLA_SERVE_BLAS=` (empty, as containers write to unset it) means no BLAS, not a usage error.
#[test]
fn an_empty_blas_variable_means_none() {
    let out = Command::new(BIN).args(["serve", "--check"]).env("VLA_SERVE_BLAS", "").env_remove("VLA_SERVE_CONFIG").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}
