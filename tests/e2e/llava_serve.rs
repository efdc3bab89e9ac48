//! LLaVA-VLA served end to end on the official-layout fixture checkpoint, with CALVIN's
//! statistics given by the config (the official checkpoint ships none): the reference's
//! actions, and its per-decoding-step trace in the REST and gRPC shapes.

mod common;

use std::path::Path;

use common::*;
use serde_json::{json, Value};

fn case(obs: &Value, name: &str) -> Value {
    obs["cases"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap_or_else(|| panic!("no case {name}")).clone()
}

/// The fixture checkpoint without its `statistics.yaml`, served with `statistics = <file>`.
fn server(scratch: &Path) -> Server {
    let tiny = fixture_dir("llava-vla").join("tiny");
    let ckpt = scratch.join("llava-vla-tiny");
    std::fs::create_dir_all(&ckpt).unwrap();
    for f in ["config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json"] {
        std::fs::copy(tiny.join(f), ckpt.join(f)).unwrap();
    }
    let stats = scratch.join("calvin-statistics.yaml");
    std::fs::copy(tiny.join("statistics.yaml"), &stats).unwrap();
    Server::with_config(&format!(
        "[[models]]\nname = \"llava\"\nfamily = \"llava-vla\"\ncheckpoint = \"{}\"\nstatistics = \"{}\"\n",
        ckpt.display(),
        stats.display()
    ))
}

fn png(obs: &Value, key: &str) -> Vec<u8> {
    std::fs::read(fixture_dir("llava-vla").join(obs[key].as_str().unwrap())).unwrap()
}

/// Exact bin centres (serde_json parses to within an ulp).
fn same_actions(got: &Value, want: &Value) -> bool {
    let flat = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect() };
    let (g, w) = (flat(got), flat(want));
    g.len() == w.len() && g.iter().zip(&w).all(|(a, b)| (a - b).abs() < 1e-12)
}

#[tokio::test]
async fn llava_vla_serves_the_reference_with_a_per_step_trace() {
    bounded(async {
        let scratch = tempfile::tempdir().unwrap();
        let s = server(scratch.path()).ready().await;
        let exp = fixture_expected("llava-vla");
        let obs = &exp["observations"][0];
        let images = json!([{"png": b64(&png(obs, "static"))}, {"png": b64(&png(obs, "gripper"))}]);
        let http = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);

        let body = json!({"instruction": obs["instruction"], "images": images, "proprio": obs["robot_obs"], "uaor": {"enabled": false}});
        let (st, r) = post(&http, &url, &body).await;
        assert_eq!(st, 200, "{r}");
        assert_eq!(r["shape"], json!([5, 7]));
        assert!(same_actions(&r["actions"], &case(obs, "off")["actions"]), "{r}");

        // A γ at which some layers of some steps fire: the trace has one entry per token.
        let want = case(obs, "entropy_partial");
        let u = &want["uaor"];
        let body = json!({"instruction": obs["instruction"], "images": images, "proprio": obs["robot_obs"], "trace": true,
            "uaor": {"gamma": u["gamma"], "alpha": u["alpha"], "trigger": "entropy"}});
        let (st, r) = post(&http, &url, &body).await;
        assert_eq!(st, 200, "{r}");
        assert!(same_actions(&r["actions"], &want["actions"]));
        let steps = r["trace"]["steps"].as_array().expect("trace.steps");
        let want_steps = want["steps"].as_array().unwrap();
        assert_eq!(steps.len(), 35, "one entry per generated action token");
        for (got, w) in steps.iter().zip(want_steps) {
            let layers = got["layers"].as_array().unwrap();
            let injected: Vec<Value> = layers.iter().map(|l| l["injected"].clone()).collect();
            assert_eq!(json!(injected), w["injected"]);
            for (l, e) in layers.iter().zip(w["entropy"].as_array().unwrap()) {
                assert!((l["entropy"].as_f64().unwrap() - e.as_f64().unwrap()).abs() <= 1e-4);
            }
        }
        assert!(steps.iter().any(|s| s["layers"].as_array().unwrap().iter().any(|l| l["injected"] == true)));

        // gRPC: the same answer bit for bit, the trace as `steps`.
        let img = |b: Vec<u8>| pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data: b })) };
        let o = pb::Observation {
            instruction: obs["instruction"].as_str().unwrap().into(),
            images: vec![img(png(obs, "static")), img(png(obs, "gripper"))],
            proprio: obs["robot_obs"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect(),
            uaor: Some(pb::UaorOverrides { gamma: u["gamma"].as_f64().map(|g| g as f32), alpha: u["alpha"].as_f64().map(|a| a as f32), ..Default::default() }),
            trace: true,
            ..Default::default()
        };
        let mut g = grpc_client(&s).await;
        let c = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        assert_eq!(c.actions.iter().map(|a| a.to_bits()).collect::<Vec<_>>(), action_bits(&r));
        let t = c.trace.unwrap();
        assert!(t.layers.is_empty());
        assert_eq!(t.steps.len(), 35);
        let info = g.get_model_info(pb::GetModelInfoRequest { name: "llava".into() }).await.unwrap().into_inner();
        assert_eq!((info.proprio_dim, info.horizon, info.action_dim, info.sampling), (Some(15), 5, 7, None));
    })
    .await
}

#[tokio::test]
async fn a_missing_statistics_file_fails_start_up_naming_it() {
    bounded(async {
        let scratch = tempfile::tempdir().unwrap();
        let tiny = fixture_dir("llava-vla").join("tiny");
        let s = Server::with_config(&format!(
            "[[models]]\nname = \"llava\"\ncheckpoint = \"{}\"\nstatistics = \"{}/nope.yaml\"\n",
            tiny.display(),
            scratch.path().display()
        ));
        let http = reqwest::Client::new();
        let mut body = Value::Null;
        for _ in 0..200 {
            // With its only model broken the server exits 1 soon after: a refused or reset
            // connection means it has, and its log must then name the file instead.
            let Ok(r) = http.get(format!("{}/readyz", s.rest)).send().await else { break };
            assert_eq!(r.status(), 503);
            body = r.json().await.unwrap_or(Value::Null);
            if body.to_string().contains("nope.yaml") {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        let mut seen = body.to_string();
        for _ in 0..40 {
            if seen.contains("nope.yaml") {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            seen = format!("{body} {}", s.log.lock().unwrap());
        }
        assert!(seen.contains("statistics") && seen.contains("nope.yaml"), "{seen}");
    })
    .await
}
