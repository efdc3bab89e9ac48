//! Safe actions end to end: adversarial checkpoints whose action head emits huge values or
//! NaN, served under `action_safety = "clip"` and `"refuse"`. Whatever the model computes, an
//! answer carries only finite actions inside the declared bounds, or no actions at all.

mod common;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::*;
use serde_json::{json, Value};

/// A tiny OpenVLA-OFT checkpoint whose action head's output bias is `bias` everywhere.
fn adversarial_checkpoint(root: &Path, name: &str, bias: f32) -> PathBuf {
    let dir = root.join(name);
    let out = std::process::Command::new(BIN).args(["synth", "openvla-oft", "--size", "tiny", "--out"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let head =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.to_string_lossy().contains("action_head--")).expect("an action head file");
    let mut tensors = candle_core::safetensors::load(&head, &Device::Cpu).unwrap();
    let key = tensors.keys().find(|k| k.ends_with("fc2.bias")).cloned().expect("fc2.bias");
    let shape = tensors[&key].shape().clone();
    let dtype = tensors[&key].dtype();
    tensors.insert(key, Tensor::full(bias, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap());
    candle_core::safetensors::save(&tensors, &head).unwrap();
    dir
}

fn model(name: &str, dir: &Path, safety: &str) -> String {
    format!("[[models]]\nname = \"{name}\"\nfamily = \"openvla-oft\"\ncheckpoint = \"{}\"\nnum_images = 2\naction_safety = \"{safety}\"\n", dir.display())
}

fn body(model: &str) -> Value {
    let mut b = predict_body();
    b["model"] = json!(model);
    b
}

fn bounds(models: &Value, name: &str) -> (Vec<f64>, Vec<f64>) {
    let m = models["models"].as_array().unwrap().iter().find(|m| m["name"] == name).unwrap();
    let v = |k: &str| m["info"][k].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    (v("action_low"), v("action_high"))
}

#[tokio::test]
async fn huge_and_nan_actions_are_clipped_or_refused_never_sent() {
    bounded(async {
        let root = tempfile::tempdir().unwrap();
        let huge = adversarial_checkpoint(root.path(), "huge", 1e6);
        let nan = adversarial_checkpoint(root.path(), "nan", f32::NAN);
        let cfg =
            [model("huge_clip", &huge, "clip"), model("huge_refuse", &huge, "refuse"), model("nan_clip", &nan, "clip"), model("nan_refuse", &nan, "refuse")]
                .concat();
        let s = Server::with_config(&cfg).ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let models: Value = c.get(format!("{}/v1/models", s.rest)).send().await.unwrap().json().await.unwrap();
        let (low, high) = bounds(&models, "huge_clip");
        assert_eq!(low.len(), 7);

        // clip: every value clamped into its bounds (a bias of 1e6 pushes each to its top),
        // and the answer says how many were clamped.
        let (status, v) = post(&c, &url, &body("huge_clip")).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(v["clipped"], 56, "{v}");
        for row in v["actions"].as_array().unwrap() {
            let row: Vec<f64> = row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            assert_eq!(row, high, "clipped to the upper bounds");
        }

        // refuse: an internal error naming the value and the bounds, and no actions.
        let (status, v) = post(&c, &url, &body("huge_refuse")).await;
        assert_eq!(status, 500, "{v}");
        assert!(v.get("actions").is_none(), "{v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains("actions[0][0]") && msg.contains("outside the declared bounds") && msg.contains("refuse"), "{msg}");

        // NaN cannot be clipped: refused under either policy.
        for name in ["nan_clip", "nan_refuse"] {
            let (status, v) = post(&c, &url, &body(name)).await;
            assert_eq!(status, 500, "{name}: {v}");
            assert!(v.get("actions").is_none());
            assert!(v["error"]["message"].as_str().unwrap().contains("non-finite"), "{name}: {v}");
        }

        // gRPC: the same gate.
        let mut g = grpc_client(&s).await;
        let mut o = observation(0);
        o.model = "huge_clip".into();
        let chunk = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        assert_eq!(chunk.clipped, 56);
        assert!(chunk.actions.chunks(7).all(|r| r == high.as_slice()), "{:?}", chunk.actions);
        for name in ["huge_refuse", "nan_clip"] {
            let mut o = observation(0);
            o.model = name.into();
            let e = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::Internal, "{name}: {e:?}");
            assert!(e.message().contains("nothing is sent"), "{}", e.message());
        }

        // /act (deploy.py's format has no flag): in-bounds values or an error status.
        let act = |m: &str| format!("{}/act?model={m}", s.rest);
        let obs = json!({
            "full_image": {"__numpy__": b64(&raw(224, 224, 1)), "dtype": "|u1", "shape": [224, 224, 3]},
            "wrist_image": {"__numpy__": b64(&raw(224, 224, 2)), "dtype": "|u1", "shape": [224, 224, 3]},
            "state": proprio(0.0), "instruction": INSTRUCTION,
        });
        let (status, v) = post(&c, &act("huge_clip"), &obs).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(v.as_array().map(Vec::len), Some(8));
        assert_eq!(post(&c, &act("nan_clip"), &obs).await.0, 500);

        let text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
        assert!(text.contains("vla_unsafe_actions_total{model=\"huge_clip\",outcome=\"clipped\"} 168"), "3 clipped chunks of 56:\n{text}");
        assert!(text.contains("vla_unsafe_actions_total{model=\"huge_refuse\",outcome=\"refused\"} 2"), "{text}");
    })
    .await
}

#[tokio::test]
async fn the_demo_answers_inside_its_declared_bounds() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let models: Value = c.get(format!("{}/v1/models", s.rest)).send().await.unwrap().json().await.unwrap();
        let (low, high) = bounds(&models, "demo");
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200, "{v}");
        // The demo's random head overshoots on some dimensions: those come back clipped.
        assert!(v["clipped"].as_u64().unwrap() > 0, "{v}");
        for row in v["actions"].as_array().unwrap() {
            for (d, x) in row.as_array().unwrap().iter().enumerate() {
                let x = x.as_f64().unwrap();
                assert!(x.is_finite() && low[d] <= x && x <= high[d], "dim {d}: {x} outside [{}, {}]", low[d], high[d]);
            }
        }
    })
    .await
}

#[test]
fn an_unknown_safety_policy_fails_at_start_naming_the_key() {
    let f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
    std::fs::write(f.path(), "[[models]]\nname = \"a\"\ncheckpoint = \"builtin:demo\"\naction_safety = \"off\"\n").unwrap();
    let out = std::process::Command::new(BIN).args(["serve", "--check", "--config"]).arg(f.path()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("models[0].action_safety") && err.contains("unknown variant `off`"), "{err}");
}
