//! `/act` end to end: an unchanged OpenVLA-OFT `deploy.py` client's payloads.

mod common;

use base64::Engine as _;
use common::*;
use serde_json::{json, Value};

fn numpy_u8(data: &[u8], shape: &[usize]) -> Value {
    json!({"__numpy__": b64(data), "dtype": "|u1", "shape": shape})
}

fn numpy_f8(values: &[f64]) -> Value {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    json!({"__numpy__": b64(&bytes), "dtype": "<f8", "shape": [values.len()]})
}

/// The LIBERO client's observation: primary and wrist frames, 8-D state, instruction.
fn observation() -> Value {
    let state: Vec<f64> = proprio(0.0).iter().map(|v| *v as f64).collect();
    json!({
        "full_image": numpy_u8(&raw(224, 224, 1), &[224, 224, 3]),
        "wrist_image": numpy_u8(&raw(224, 224, 2), &[224, 224, 3]),
        "state": numpy_f8(&state),
        "instruction": INSTRUCTION,
    })
}

fn decode_chunk(v: &Value) -> Vec<u64> {
    let arrays = v.as_array().expect("a list of arrays");
    assert_eq!(arrays.len(), 8);
    arrays
        .iter()
        .flat_map(|a| {
            assert_eq!((a["dtype"].as_str(), &a["shape"]), (Some("<f8"), &json!([7])));
            let bytes = base64::engine::general_purpose::STANDARD.decode(a["__numpy__"].as_str().unwrap()).unwrap();
            bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()).to_bits()).collect::<Vec<_>>()
        })
        .collect()
}

#[tokio::test]
async fn act_answers_like_deploy_py_and_matches_v1_predict() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/act", s.rest);
        let (status, plain) = post(&c, &url, &observation()).await;
        assert_eq!(status, 200, "{plain}");
        let bits = decode_chunk(&plain);
        // The same pixels through /v1/predict give the same actions, bit for bit.
        let mut body = predict_body();
        body["trace"] = json!(false);
        let (_, v) = post(&c, &format!("{}/v1/predict", s.rest), &body).await;
        assert_eq!(bits, action_bits(&v));
        // The double-encoded envelope gets a JSON string back.
        let (status, wrapped) = post(&c, &url, &json!({"encoded": observation().to_string()})).await;
        assert_eq!(status, 200);
        let inner: Value = serde_json::from_str(wrapped.as_str().expect("a JSON string")).unwrap();
        assert_eq!(decode_chunk(&inner), bits);
    })
    .await
}

#[tokio::test]
async fn act_failures_are_4xx_json_never_200_error() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/act", s.rest);
        let mut cases: Vec<(&str, Value)> = Vec::new();
        let mut o = observation();
        o.as_object_mut().unwrap().remove("full_image");
        cases.push(("full_image", o));
        let mut o = observation();
        o["full_image"]["dtype"] = json!("<i2");
        cases.push(("full_image.dtype", o));
        let mut o = observation();
        o["wrist_image"]["shape"] = json!([224, 224, 4]);
        cases.push(("wrist_image", o));
        let mut o = observation();
        o["state"] = numpy_f8(&[0.0; 3]);
        // Named as the payload names it, not as the shared decoder does (`proprio`).
        cases.push(("state", o));
        let mut o = observation();
        o["instruction"] = json!(42);
        cases.push(("instruction", o));
        cases.push(("encoded", json!({"encoded": "{broken"})));
        for (want, body) in &cases {
            let (status, v) = post(&c, &url, body).await;
            assert_eq!(status, 400, "{want}: {v}");
            assert_eq!(v["error"]["field"], *want, "{v}");
        }
        assert_eq!(post(&c, &url, &observation()).await.0, 200);
    })
    .await
}
