//! CogACT served end to end on the official-layout fixture checkpoint: the tokenizer given
//! by the config (the official repos ship none), per-request noise / steps / guidance over
//! REST and gRPC reproducing the reference chunks, the model's sampling metadata, and the
//! per-session adaptive ensemble reproducing SimplerEnv's.

mod common;

use std::path::Path;

use common::*;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

fn case(obs: &Value, name: &str) -> Value {
    obs["cases"].as_array().unwrap().iter().find(|c| c["name"] == name).unwrap_or_else(|| panic!("no case {name}")).clone()
}

fn noise(file: &str) -> Vec<f32> {
    let t = candle_core::Tensor::read_npy(fixture_dir("cogact").join(file)).unwrap();
    assert_eq!(t.dims(), [16, 7]);
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The fixture checkpoint without its tokenizer files, and the config serving it.
fn server(scratch: &Path) -> Server {
    let tiny = fixture_dir("cogact").join("tiny");
    let ckpt = scratch.join("CogACT-tiny");
    std::fs::create_dir_all(ckpt.join("checkpoints")).unwrap();
    for f in ["config.json", "dataset_statistics.json", "checkpoints/CogACT-tiny.pt"] {
        std::fs::copy(tiny.join(f), ckpt.join(f)).unwrap();
    }
    Server::with_config(&format!(
        r#"
[[models]]
name = "cogact"
family = "cogact"
checkpoint = "{}"
unnorm_key = "fractal20220817_data"
tokenizer = "{}"
ensemble = {{ horizon = 2, alpha = 0.1 }}
"#,
        ckpt.display(),
        tiny.join("tokenizer.json").display()
    ))
}

fn rest_body(obs: &Value, noise: &[f32], extra: Value) -> Value {
    let png = std::fs::read(fixture_dir("cogact").join(obs["image"].as_str().unwrap())).unwrap();
    let rows: Vec<&[f32]> = noise.chunks(7).collect();
    let mut body = json!({"instruction": obs["instruction"], "images": [{"png": b64(&png)}], "noise": rows, "trace": true});
    body.as_object_mut().unwrap().extend(extra.as_object().unwrap().clone());
    body
}

fn grpc_obs(obs: &Value, timestep: u64) -> pb::Observation {
    let png = std::fs::read(fixture_dir("cogact").join(obs["image"].as_str().unwrap())).unwrap();
    let image = pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data: png })) };
    let off = pb::UaorOverrides { enabled: Some(false), ..Default::default() };
    pb::Observation { instruction: obs["instruction"].as_str().unwrap().into(), images: vec![image], uaor: Some(off), timestep, ..Default::default() }
}

/// The served fixture, its reference and obs 0's noise.
struct Served {
    server: Server,
    exp: Value,
    noise: Vec<f32>,
    http: reqwest::Client,
    url: String,
    _scratch: tempfile::TempDir,
}

impl Served {
    async fn start() -> Self {
        let scratch = tempfile::tempdir().unwrap();
        let server = server(scratch.path()).ready().await;
        let url = format!("{}/v1/predict", server.rest);
        Self { server, exp: fixture_expected("cogact"), noise: noise("obs0_noise.npy"), http: reqwest::Client::new(), url, _scratch: scratch }
    }
}

fn rows(c: &pb::ActionChunk) -> Value {
    json!(c.actions.chunks(c.shape[1] as usize).collect::<Vec<_>>())
}

#[tokio::test]
async fn cogact_serves_the_reference_chunks_with_per_request_sampling() {
    bounded(async {
        let f = Served::start().await;
        let (s, http, url, n0) = (&f.server, &f.http, &f.url, &f.noise);
        let obs0 = &f.exp["observations"][0];

        // REST, UaOR off, the reference's initial noise.
        let (st, r) = post(http, url, &rest_body(obs0, n0, json!({"uaor": {"enabled": false}}))).await;
        assert_eq!(st, 200, "{r}");
        assert_eq!(r["shape"], json!([16, 7]));
        assert!(max_rel(&r["actions"], &case(obs0, "off")["actions"]) < 1e-4);

        // REST, UaOR on with the case's γ/α: the same chunk and the same decisions.
        let on = case(obs0, "entropy_g060_a005");
        let (st, r) = post(http, url, &rest_body(obs0, n0, json!({"uaor": {"gamma": 0.6, "alpha": 0.05}}))).await;
        assert_eq!(st, 200, "{r}");
        assert!(max_rel(&r["actions"], &on["actions"]) < 1e-4);
        let injected: Vec<bool> = r["trace"]["layers"].as_array().unwrap().iter().map(|l| l["injected"].as_bool().unwrap()).collect();
        assert_eq!(json!(injected), on["injected"]);

        // gRPC, 5 DDIM steps at guidance 3 with the noise as a flat list.
        let mut g = grpc_client(s).await;
        let mut o = grpc_obs(obs0, 0);
        (o.noise, o.steps, o.guidance) = (n0.clone(), Some(5), Some(3.0));
        let c = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        assert!(max_rel(&rows(&c), &case(obs0, "ddim5_cfg3")["actions"]) < 1e-4);
        assert!(c.ensembled_action.is_empty(), "Predict carries no ensemble");

        // A seed alone reproduces the seeded case.
        let mut o = grpc_obs(obs0, 0);
        o.seed = Some(7);
        let c = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        assert!(max_rel(&rows(&c), &case(obs0, "seed")["actions"]) < 1e-4);

        // What a client reads before its first call.
        let info = g.get_model_info(pb::GetModelInfoRequest { name: "cogact".into() }).await.unwrap().into_inner();
        let sampling = info.sampling.expect("a sampling head");
        assert_eq!((sampling.noise_shape, sampling.default_steps, sampling.max_steps, sampling.default_guidance), (vec![16, 7], 10, 100, Some(1.5)));
        assert_eq!((info.horizon, info.action_dim, info.proprio_dim), (16, 7, None));
    })
    .await
}

#[tokio::test]
async fn bad_sampling_knobs_are_refused_by_field_and_the_model_keeps_serving() {
    bounded(async {
        let f = Served::start().await;
        let (http, url, n0) = (&f.http, &f.url, &f.noise);
        let obs0 = &f.exp["observations"][0];
        let off = json!({"uaor": {"enabled": false}});
        let cases = [
            (rest_body(obs0, &n0[..100], off.clone()), "noise"),
            (rest_body(obs0, n0, json!({"uaor": {"enabled": false}, "steps": 0})), "steps"),
            (rest_body(obs0, n0, json!({"uaor": {"enabled": false}, "steps": 101})), "steps"),
            // 11 DDIM steps: no integer stride of the 100-step schedule gives exactly 11
            // (stride 9 gives 12, stride 10 gives 10); only the policy knows this.
            (rest_body(obs0, n0, json!({"uaor": {"enabled": false}, "steps": 11})), "steps"),
            (rest_body(obs0, n0, json!({"uaor": {"enabled": false}, "guidance": -1.0})), "guidance"),
        ];
        for (body, field) in cases {
            let (st, r) = post(http, url, &body).await;
            assert_eq!(st, 400, "{field}: {r}");
            assert_eq!(r["error"]["field"], field, "{r}");
        }
        let (st, r) = post(http, url, &rest_body(obs0, n0, off)).await;
        assert_eq!(st, 200);
        assert!(max_rel(&r["actions"], &case(obs0, "off")["actions"]) < 1e-4);
    })
    .await
}

#[tokio::test]
async fn a_session_answers_simplerenv_adaptive_ensemble() {
    bounded(async {
        let scratch = tempfile::tempdir().unwrap();
        let s = server(scratch.path()).ready().await;
        let exp = fixture_expected("cogact");
        let e = &exp["ensemble"];
        assert_eq!((e["horizon"].as_u64(), e["alpha"].as_f64()), (Some(2), Some(0.1)), "the config above mirrors the fixture");
        let obs = &exp["observations"][e["obs"].as_u64().unwrap() as usize];
        let n0 = noise("obs0_noise.npy");
        // The reference fed these cases' chunks, in order, to SimplerEnv's ensembler.
        let frames: Vec<pb::Observation> = e["chunks"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(t, name)| {
                let c = case(obs, name.as_str().unwrap());
                let mut o = grpc_obs(obs, t as u64);
                match &c["noise"] {
                    Value::String(_) => o.noise = n0.clone(),
                    seeded => o.seed = seeded["seed"].as_u64(),
                }
                o.steps = c["steps"].as_u64().map(|n| n as u32);
                o.guidance = c["guidance"].as_f64().map(|g| g as f32);
                o
            })
            .collect();
        let mut g = grpc_client(&s).await;
        let mut out = g.session(tokio_stream::iter(frames.clone())).await.unwrap().into_inner();
        let mut got = Vec::new();
        while let Some(c) = out.next().await {
            got.push(c.unwrap().ensembled_action);
        }
        assert!(max_rel(&json!(got), &e["outputs"]) < 1e-4, "{got:?}");
        // Timestep 0 starts a new episode: the first answer is the first chunk's own entry 0.
        let mut again = g.session(tokio_stream::iter(frames[..1].to_vec())).await.unwrap().into_inner();
        let first = again.next().await.unwrap().unwrap();
        assert_eq!(first.ensembled_action, first.actions[..7].to_vec());
    })
    .await
}
