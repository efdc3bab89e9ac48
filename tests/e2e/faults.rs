//! Faults: a client that hangs up mid-session, deadlines that pass before compute, SIGTERM
//! during a session, corrupt checkpoints, a model that fails beside one that serves, and (with
//! `--features fault-injection`) a model that panics inside `predict`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

#[tokio::test]
async fn a_session_whose_client_hangs_up_mid_frame_is_not_computed() {
    bounded(async {
        // A lone frame waits 500 ms in the batcher for batch-mates; the client leaves first.
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 500").ready().await;
        let mut g = grpc_client(&s).await;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut out = g.session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
        tx.send(observation(0)).await.unwrap();
        // Still waiting after 100 ms: then hang up (drop both directions).
        assert!(tokio::time::timeout(Duration::from_millis(100), out.next()).await.is_err());
        drop(out);
        drop(tx);
        drop(g);
        let text = wait_for_metric(&s, "vla_dropped_total{model=\"demo\",reason=\"cancelled\"} 1").await;
        assert!(!text.contains("vla_batch_size_count"), "the abandoned frame was computed:\n{text}");
        // The engine serves the next caller.
        let (status, _) = post(&reqwest::Client::new(), &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200);
    })
    .await
}

#[tokio::test]
async fn the_default_deadline_skips_a_session_frame_before_compute() {
    bounded(async {
        // Session frames carry the configured default deadline (200 ms); the lone frame would
        // wait 1 s for batch-mates, so it expires first and is never computed.
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 1000\ndefault_deadline_ms = 200").ready().await;
        let mut g = grpc_client(&s).await;
        let started = std::time::Instant::now();
        let mut out = g.session(tokio_stream::iter(vec![observation(0)])).await.unwrap().into_inner();
        // The frame is answered in the stream with its error; the stream stays open.
        let e = out.next().await.unwrap().unwrap().error.expect("a per-frame error");
        assert_eq!(e.code, "deadline_exceeded", "{e:?}");
        assert!(started.elapsed() < Duration::from_millis(900), "answered after {:?}", started.elapsed());
        let text = wait_for_metric(&s, "vla_dropped_total{model=\"demo\",reason=\"deadline\"} 1").await;
        assert!(!text.contains("vla_batch_size_count"), "nothing was computed:\n{text}");
    })
    .await
}

#[tokio::test]
async fn sigterm_during_a_session_answers_the_frame_in_flight_and_exits_zero() {
    bounded(async {
        let mut s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 400").ready().await;
        let mut g = grpc_client(&s).await;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut out = g.session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
        tx.send(observation(7)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        let exit = tokio::task::spawn_blocking(move || {
            let st = s.terminate();
            (st, s)
        });
        let chunk = out.next().await.unwrap().expect("the in-flight frame is answered");
        assert_eq!((chunk.timestep, chunk.shape), (7, vec![8, 7]));
        // The client ends its session; the server then finishes.
        drop(tx);
        let (status, s) = exit.await.unwrap();
        assert!(status.success(), "exit {status:?}; log:\n{}", s.log());
        assert!(s.log().contains("drained"), "{}", s.log());
    })
    .await
}

/// A fresh tiny OpenVLA-OFT checkpoint.
fn synth(root: &Path, name: &str) -> PathBuf {
    let dir = root.join(name);
    let out = Command::new(BIN).args(["synth", "openvla-oft", "--size", "tiny", "--out"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    dir
}

fn truncate(path: &Path) {
    let len = std::fs::metadata(path).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.set_len(len / 2).unwrap();
}

fn corrupt_head(path: &Path) {
    // The safetensors header length (first 8 bytes) now points past the end of the file.
    let mut bytes = std::fs::read(path).unwrap();
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

fn model_toml(name: &str, dir: &Path) -> String {
    format!("[[models]]\nname = \"{name}\"\nfamily = \"openvla-oft\"\ncheckpoint = \"{}\"\nnum_images = 2\n", dir.display())
}

/// Starts a server on `cfg` and waits (bounded) for it to exit; returns status and stderr.
fn run_until_exit(cfg: &str) -> (std::process::ExitStatus, String) {
    let f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
    std::fs::write(f.path(), cfg).unwrap();
    let mut child = Command::new(BIN)
        .args(["serve", "--rest-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--config"])
        .arg(f.path())
        .env_remove("VLA_SERVE_CONFIG")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
            return (status, err);
        }
        if started.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("the server kept running with no loadable model");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Damages a checkpoint directory; returns the file it broke.
type Damage = fn(&Path) -> PathBuf;

#[test]
fn a_truncated_or_corrupt_checkpoint_fails_start_up_naming_the_file() {
    let root = tempfile::tempdir().unwrap();
    let cases: [(&str, Damage); 4] = [
        ("model-00001-of-00002.safetensors", |d| {
            let p = d.join("model-00001-of-00002.safetensors");
            truncate(&p);
            p
        }),
        ("action_head--150000_checkpoint.safetensors", |d| {
            let p = d.join("action_head--150000_checkpoint.safetensors");
            corrupt_head(&p);
            p
        }),
        ("config.json", |d| {
            let p = d.join("config.json");
            std::fs::write(&p, "{\"model_type\": \"openvla\", ").unwrap();
            p
        }),
        ("dataset_statistics.json", |d| {
            let p = d.join("dataset_statistics.json");
            truncate(&p);
            p
        }),
    ];
    for (i, (name, damage)) in cases.iter().enumerate() {
        let dir = synth(root.path(), &format!("ckpt{i}"));
        let file = damage(&dir);
        let (status, err) = run_until_exit(&model_toml("broken", &dir));
        assert!(!status.success(), "{name}: exit {status:?}");
        assert!(err.contains("no model could be loaded") && err.contains("model `broken`"), "{name}: {err}");
        let exit_line = err.lines().find(|l| l.contains("no model could be loaded")).unwrap_or_default();
        assert_eq!(exit_line.matches("model `broken`").count(), 1, "{name}: the model is named once: {exit_line}");
        assert!(err.contains(&file.display().to_string()) || err.contains(name), "{name}: the error does not name the file:\n{err}");
    }
}

#[tokio::test]
async fn a_model_that_fails_to_load_does_not_take_the_others_down() {
    bounded(async {
        let root = tempfile::tempdir().unwrap();
        let dir = synth(root.path(), "broken");
        truncate(&dir.join("model-00002-of-00002.safetensors"));
        let s = Server::with_config(&format!("{DEMO_MODEL}\n{}", model_toml("broken", &dir)));
        let c = reqwest::Client::new();
        let mut ready = Value::Null;
        for _ in 0..400 {
            let r = c.get(format!("{}/readyz", s.rest)).send().await.unwrap();
            assert_eq!(r.status(), 503, "never ready with a failed model");
            ready = r.json().await.unwrap();
            if ready["models"][0]["state"] == "ready" && ready["models"][1]["state"] == "failed" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        assert_eq!(ready["models"][1]["state"], "failed", "{ready}");
        let error = ready["models"][1]["error"].as_str().unwrap();
        assert!(error.contains("model-00002-of-00002.safetensors"), "{ready}");
        // Clients see no absolute paths; the log keeps them for the operator.
        let root_path = root.path().display().to_string();
        assert!(!error.contains(&root_path) && !error.contains("/tmp/"), "{error}");
        assert!(s.log().contains(&root_path), "the log names the full path");
        let url = format!("{}/v1/predict", s.rest);
        let mut b = predict_body();
        b["model"] = json!("demo");
        assert_eq!(post(&c, &url, &b).await.0, 200);
        b["model"] = json!("broken");
        let (status, v) = post(&c, &url, &b).await;
        assert_eq!((status, v["error"]["code"].as_str()), (503, Some("unavailable")), "{v}");
        let mut g = grpc_client(&s).await;
        let mut o = observation(0);
        o.model = "broken".into();
        assert_eq!(g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err().code(), tonic::Code::Unavailable);
        o = observation(0);
        o.model = "demo".into();
        assert!(g.predict(pb::PredictRequest { observation: Some(o) }).await.is_ok());
    })
    .await
}

/// Sets the LLM depth the OpenVLA-OFT loader reads (`text_config.num_hidden_layers`).
fn set_llm_layers(dir: &Path, layers: usize) {
    let path = dir.join("config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg["text_config"]["num_hidden_layers"] = json!(layers);
    std::fs::write(&path, cfg.to_string()).unwrap();
}

/// Issue 24 item 7: a `config.json` with fewer layers than the weights loaded silently and
/// served a truncated model; more layers than the weights named only a tensor.
#[test]
fn a_config_whose_layers_differ_from_the_weights_fails_to_load_naming_the_layers() {
    let root = tempfile::tempdir().unwrap();
    for (layers, want) in [
        (2, "weights hold layers 0–3 of `language_model.model.layers`, config.json says 2"),
        (0, "weights hold layers 0–3 of `language_model.model.layers`, config.json says 0"),
        (6, "missing tensor `language_model.model.layers.4.input_layernorm.weight` (expected shape [64]): weights hold layers 0–3, config.json says 6"),
    ] {
        let dir = synth(root.path(), &format!("layers{layers}"));
        set_llm_layers(&dir, layers);
        let (status, err) = run_until_exit(&model_toml("cut", &dir));
        assert!(!status.success(), "{layers} layers: exit {status:?}");
        assert!(err.contains("model `cut`") && err.contains(want), "{layers} layers: {err}");
    }
}

#[tokio::test]
async fn allow_unused_weights_serves_a_deliberately_truncated_model_with_a_warning() {
    bounded(async {
        let root = tempfile::tempdir().unwrap();
        for layers in [2, 0] {
            let dir = synth(root.path(), &format!("cut{layers}"));
            set_llm_layers(&dir, layers);
            let s = Server::with_config(&format!("{}allow_unused_weights = true\n", model_toml("cut", &dir))).ready().await;
            let mut body = predict_body();
            if layers == 0 {
                // UaOR needs a layer to act in; the bare truncated model still answers.
                body["uaor"] = json!({"enabled": false});
            }
            let (status, v) = post(&reqwest::Client::new(), &format!("{}/v1/predict", s.rest), &body).await;
            assert_eq!(status, 200, "{layers} layers: {v}");
            assert_eq!(v["shape"], json!([8, 7]), "{layers} layers: {v}");
            if layers > 0 {
                assert_eq!(v["trace"]["layers"].as_array().map_or(0, Vec::len), layers, "the truncated model answered: {v}");
            }
            let log = s.log();
            let warning = log.lines().find(|l| l.contains("WARN") && l.contains("allow_unused_weights = true"));
            assert!(warning.is_some_and(|w| w.contains("weights hold layers 0–3")), "no warning naming the layers:\n{log}");
        }
    })
    .await
}

/// Needs the engine's fault hook: `cargo test -p vla-serve --features fault-injection --test e2e_faults`.
#[cfg(feature = "fault-injection")]
mod panics {
    use super::*;

    /// `fault::PANIC_PROPRIO`: a sample with this first proprio value panics in `predict`.
    const PANIC: f32 = -12345.0;

    fn poisoned() -> Value {
        let mut b = predict_body();
        b["proprio"][0] = json!(PANIC);
        b
    }

    #[tokio::test]
    async fn a_panicking_model_answers_internal_and_the_engine_keeps_serving() {
        bounded(async {
            let s = Server::demo().ready().await;
            let c = reqwest::Client::new();
            let url = format!("{}/v1/predict", s.rest);
            let (_, before) = post(&c, &url, &predict_body()).await;
            let (status, v) = post(&c, &url, &poisoned()).await;
            assert_eq!((status, v["error"]["code"].as_str()), (500, Some("internal")), "{v}");
            assert!(v["error"]["message"].as_str().unwrap().contains("panicked"), "{v}");
            let mut g = grpc_client(&s).await;
            let mut o = observation(0);
            o.proprio[0] = PANIC;
            let e = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::Internal, "{e:?}");
            // Same answers as before the panics, on both APIs.
            let (status, after) = post(&c, &url, &predict_body()).await;
            assert_eq!(status, 200);
            assert_eq!(action_bits(&after), action_bits(&before));
            let chunk = g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.unwrap().into_inner().chunk.unwrap();
            assert_eq!(chunk.actions.iter().map(|a| a.to_bits()).collect::<Vec<_>>(), action_bits(&before));
            assert!(s.log().contains("the model panicked"), "{}", s.log());
        })
        .await
    }

    #[tokio::test]
    async fn a_panic_in_a_batch_does_not_fail_its_batch_mates() {
        bounded(async {
            let s = Server::demo_with("[limits]\nmax_batch = 8\nbatch_wait_ms = 500").ready().await;
            let c = reqwest::Client::new();
            let url = format!("{}/v1/predict", s.rest);
            let good = |i: usize| {
                let mut b = predict_body();
                b["proprio"] = json!(proprio(i as f32 * 0.05));
                b
            };
            let mut solo = Vec::new();
            for i in 1..4 {
                solo.push(post(&c, &url, &good(i)).await.1);
            }
            let calls: Vec<_> = (0..4)
                .map(|i| {
                    let (c, url) = (c.clone(), url.clone());
                    let body = if i == 0 { poisoned() } else { good(i) };
                    tokio::spawn(async move { post(&c, &url, &body).await })
                })
                .collect();
            let mut batched = false;
            for (i, h) in calls.into_iter().enumerate() {
                let (status, v) = h.await.unwrap();
                if i == 0 {
                    assert_eq!(status, 500, "{v}");
                } else {
                    assert_eq!(status, 200, "batch-mate {i} failed with the poisoned sample: {v}");
                    assert_eq!(action_bits(&v), action_bits(&solo[i - 1]), "batch-mate {i}");
                    batched |= v["batch_size"].as_u64() == Some(4);
                }
            }
            // They did share the poisoned sample's batch (the batch failed, each then ran alone).
            assert!(batched, "the poisoned sample never shared a batch");
        })
        .await
    }
}
