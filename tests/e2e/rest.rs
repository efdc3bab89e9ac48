//! REST end to end: the real binary on free loopback ports, driven with reqwest and curl.

mod common;

use std::time::Duration;

use common::*;
use serde_json::{json, Value};

#[tokio::test]
async fn predict_answers_an_8x7_chunk_with_trace_and_timing() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(v["model"], "demo");
        assert_eq!(v["shape"], json!([8, 7]));
        let rows = v["actions"].as_array().unwrap();
        assert_eq!(rows.len(), 8);
        assert!(rows.iter().all(|r| r.as_array().unwrap().len() == 7 && r.as_array().unwrap().iter().all(|x| x.as_f64().unwrap().is_finite())));
        let layers = v["trace"]["layers"].as_array().unwrap();
        assert_eq!(layers.len(), 4);
        assert!(layers.iter().all(|l| l["entropy"].as_f64().is_some_and(|e| (0.0..=1.0).contains(&e))));
        for k in ["queue", "preprocess", "model", "total"] {
            assert!(v["timing_ms"][k].as_f64().is_some_and(|t| t >= 0.0), "timing_ms.{k} in {v}");
        }
        // Naming the model gives the same answer; no trace unless asked.
        let mut body = predict_body();
        body["model"] = json!("demo");
        body["trace"] = json!(false);
        let (status, named) = post(&c, &format!("{}/v1/predict", s.rest), &body).await;
        assert_eq!(status, 200);
        assert_eq!(action_bits(&named), action_bits(&v));
        assert!(named.get("trace").is_none());
    })
    .await
}

#[tokio::test]
async fn gamma_and_alpha_overrides_change_the_trace() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let (_, base) = post(&c, &url, &predict_body()).await;
        // The demo's entropies sit near 0.5-0.6: the default gamma 0.8 never fires.
        assert!(injected_layers(&base).is_empty(), "{base}");
        let mut body = predict_body();
        body["uaor"] = json!({"gamma": 0.3, "alpha": 0.05, "trigger": "entropy"});
        let (status, low) = post(&c, &url, &body).await;
        assert_eq!(status, 200, "{low}");
        assert!(!injected_layers(&low).is_empty(), "gamma 0.3 should inject: {low}");
        assert_ne!(action_bits(&low), action_bits(&base));
        // A larger alpha blends more: same layers fire, different actions.
        body["uaor"] = json!({"gamma": 0.3, "alpha": 0.5});
        let (_, strong) = post(&c, &url, &body).await;
        assert_eq!(injected_layers(&strong), injected_layers(&low));
        assert_ne!(action_bits(&strong), action_bits(&low));
        // Off: nothing injected, the same answer as the never-firing default.
        body["uaor"] = json!({"enabled": false});
        let (status, off) = post(&c, &url, &body).await;
        assert_eq!(status, 200, "{off}");
        assert!(injected_layers(&off).is_empty());
        assert_eq!(action_bits(&off), action_bits(&base));
    })
    .await
}

fn field(v: &Value) -> String {
    v["error"]["field"].as_str().unwrap_or("<none>").to_string()
}

#[tokio::test]
async fn bad_input_is_400_naming_the_field_and_the_server_keeps_serving() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let (_, before) = post(&c, &url, &predict_body()).await;
        let mut cases: Vec<(&str, Value)> = Vec::new();
        let mut b = predict_body();
        b["images"][0] = json!({"png": "***not base64***"});
        cases.push(("images[0].png", b));
        let mut b = predict_body();
        b["images"][1] = json!({"png": b64(b"definitely not a png")});
        cases.push(("images[1]", b));
        let mut b = predict_body();
        b["images"].as_array_mut().unwrap().pop();
        cases.push(("images", b));
        let mut b = predict_body();
        b["images"][0] = json!({"raw": b64(&[0u8; 100]), "height": 224, "width": 224, "channels": 3});
        cases.push(("images[0].raw", b));
        let mut b = predict_body();
        b["proprio"] = json!([0.0, 0.0, 0.0]);
        cases.push(("proprio", b));
        let mut b = predict_body();
        b["uaor"] = json!({"gamma": 1.5});
        cases.push(("uaor.gamma", b));
        let mut b = predict_body();
        b["uaor"] = json!({"trigger": "sometimes"});
        cases.push(("uaor.trigger", b));
        let mut b = predict_body();
        b.as_object_mut().unwrap().remove("instruction");
        cases.push(("instruction", b));
        let mut b = predict_body();
        b["colour"] = json!("red");
        cases.push(("colour", b));
        for (want, body) in &cases {
            let (status, v) = post(&c, &url, body).await;
            assert_eq!(status, 400, "{want}: {v}");
            assert_eq!(v["error"]["code"], "invalid_argument");
            assert_eq!(field(&v), *want, "{v}");
            assert!(v["error"]["message"].as_str().unwrap().contains(want), "{v}");
        }
        let r = c.post(&url).body("{not json").send().await.unwrap();
        assert_eq!(r.status(), 400);
        let mut b = predict_body();
        b["model"] = json!("nope");
        let (status, v) = post(&c, &url, &b).await;
        assert_eq!((status, field(&v)), (404, "model".to_string()), "{v}");
        let (status, after) = post(&c, &url, &predict_body()).await;
        assert_eq!(status, 200);
        assert_eq!(action_bits(&after), action_bits(&before));
    })
    .await
}

#[tokio::test]
async fn oversized_body_is_413() {
    bounded(async {
        let s = Server::demo_with("[limits]\nmax_request_bytes = 4096").ready().await;
        let c = reqwest::Client::new();
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 413, "{v}");
        assert_eq!(v["error"]["code"], "payload_too_large");
    })
    .await
}

#[tokio::test]
async fn bearer_token_guards_the_api_but_not_health() {
    bounded(async {
        let s = Server::demo_with("[server]\nauth_token = \"s3cret\"").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let r = c.post(&url).json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 401);
        let r = c.post(&url).bearer_auth("wrong").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 401);
        let r = c.post(&url).bearer_auth("s3cret").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 200);
        let r = c.get(format!("{}/v1/models", s.rest)).send().await.unwrap();
        assert_eq!(r.status(), 401);
        let r = c.get(format!("{}/healthz", s.rest)).send().await.unwrap();
        assert_eq!(r.status(), 200);
        // gRPC too.
        let mut g = grpc_client(&s).await;
        let err = g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::Unauthenticated);
        let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
        req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(g.predict(req).await.is_ok());
        // RFC 7235: the scheme is case-insensitive.
        let r = c.post(&url).header("authorization", "bearer s3cret").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 200);
        // /readyz stays open, but tells only ready / not ready per model without the token.
        let open: Value = c.get(format!("{}/readyz", s.rest)).send().await.unwrap().json().await.unwrap();
        assert_eq!(open, json!({"ready": true, "models": [{"name": "demo", "ready": true}]}));
        let full: Value = c.get(format!("{}/readyz", s.rest)).bearer_auth("s3cret").send().await.unwrap().json().await.unwrap();
        assert_eq!(full["models"][0]["info"]["action_dim"], 7, "{full}");
        // Reflection follows the token.
        assert_eq!(list_services(&s, None).await.err(), Some(tonic::Code::Unauthenticated));
        assert!(list_services(&s, Some("s3cret")).await.is_ok_and(|names| names.iter().any(|n| n == "vla.v1.PolicyService")));
        let opened = Server::demo_with("[server]\nauth_token = \"s3cret\"\nopen_reflection = true").ready().await;
        assert!(list_services(&opened, None).await.is_ok());
    })
    .await
}

/// The services gRPC reflection lists, or the call's error code.
async fn list_services(s: &Server, token: Option<&str>) -> Result<Vec<String>, tonic::Code> {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.unwrap();
    let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut call = tonic::Request::new(tokio_stream::iter(vec![req]));
    if let Some(t) = token {
        call.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    let mut resp = ServerReflectionClient::new(channel).server_reflection_info(call).await.map_err(|e| e.code())?.into_inner();
    let msg = resp.message().await.map_err(|e| e.code())?.ok_or(tonic::Code::Unknown)?;
    match msg.message_response {
        Some(MessageResponse::ListServicesResponse(list)) => Ok(list.service.into_iter().map(|s| s.name).collect()),
        _ => Err(tonic::Code::Unknown),
    }
}

#[tokio::test]
async fn a_wrong_method_gets_a_json_405() {
    bounded(async {
        let s = Server::demo().ready().await;
        let r = reqwest::get(format!("{}/v1/predict", s.rest)).await.unwrap();
        assert_eq!(r.status(), 405);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["error"]["code"], "method_not_allowed", "{v}");
        assert!(v["error"]["message"].as_str().is_some_and(|m| m.contains("GET")), "{v}");
    })
    .await
}

#[tokio::test]
async fn a_full_queue_answers_429_at_once() {
    bounded(async {
        // One computing, one queued: of 12 simultaneous requests the rest overflow.
        let s = Server::demo_with("[limits]\nqueue_depth = 1\nmax_batch = 1\nbatch_wait_ms = 0").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let calls: Vec<_> = (0..12)
            .map(|_| {
                let (c, url, body) = (c.clone(), url.clone(), predict_body());
                tokio::spawn(async move {
                    let t = std::time::Instant::now();
                    let (status, v) = post(&c, &url, &body).await;
                    (status, v, t.elapsed())
                })
            })
            .collect();
        let mut codes = Vec::new();
        for h in calls {
            let (status, v, took) = h.await.unwrap();
            if status == 429 {
                assert_eq!(v["error"]["code"], "resource_exhausted");
                assert!(took < Duration::from_secs(2), "429 took {took:?}");
            }
            codes.push(status);
        }
        assert!(codes.contains(&200) && codes.contains(&429), "{codes:?}");
        assert!(codes.iter().all(|c| *c == 200 || *c == 429), "{codes:?}");
    })
    .await
}

#[tokio::test]
async fn an_expired_deadline_answers_504_and_is_not_computed() {
    bounded(async {
        // The first request holds the batcher 300 ms; the second (another instruction, so
        // another batch) expires while it waits, and is dropped before compute.
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 300").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let first = tokio::spawn({
            let (c, url) = (c.clone(), url.clone());
            async move { post(&c, &url, &predict_body()).await }
        });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut b = predict_body();
        b["instruction"] = json!("open the drawer");
        let r = c.post(&url).header("x-deadline-ms", "50").json(&b).send().await.unwrap();
        assert_eq!(r.status(), 504);
        assert_eq!(first.await.unwrap().0, 200);
        let text = wait_metric(&c, &s, "vla_dropped_total{model=\"demo\",reason=\"deadline\"} 1").await;
        assert!(text.contains("vla_requests_total{model=\"demo\",api=\"rest\",code=\"deadline_exceeded\"} 1"), "{text}");
    })
    .await
}

async fn wait_metric(c: &reqwest::Client, s: &Server, line: &str) -> String {
    for _ in 0..100 {
        let text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
        if text.contains(line) {
            return text;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("metric `{line}` never appeared");
}

#[tokio::test]
async fn health_readiness_models_and_metrics() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let h: Value = c.get(format!("{}/healthz", s.rest)).send().await.unwrap().json().await.unwrap();
        assert_eq!(h["status"], "ok");
        let r: Value = c.get(format!("{}/readyz", s.rest)).send().await.unwrap().json().await.unwrap();
        assert_eq!(r["ready"], true);
        let m: Value = c.get(format!("{}/v1/models", s.rest)).send().await.unwrap().json().await.unwrap();
        let info = &m["models"][0]["info"];
        assert_eq!((info["family"].as_str(), info["horizon"].as_u64(), info["action_dim"].as_u64()), (Some("openvla-oft"), Some(8), Some(7)));
        assert_eq!(info["cameras"], json!(["primary", "wrist"]));
        let mut b = predict_body();
        b["uaor"] = json!({"gamma": 0.0});
        assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &b).await.0, 200);
        b["proprio"] = json!([1.0]);
        assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &b).await.0, 400);
        let text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
        for want in [
            "vla_requests_total{model=\"demo\",api=\"rest\",code=\"ok\"} 1",
            "vla_request_errors_total{model=\"demo\",api=\"rest\",code=\"invalid_argument\"} 1",
            "vla_latency_seconds_count{model=\"demo\",stage=\"total\"} 1",
            "vla_batch_size_count{model=\"demo\"} 1",
            "vla_uaor_injections_total{model=\"demo\",layer=\"1\"} 1",
            "vla_model_ready{model=\"demo\"} 1",
        ] {
            assert!(text.contains(want), "missing `{want}` in:\n{text}");
        }
    })
    .await
}

#[tokio::test]
async fn readyz_is_503_while_a_model_is_not_loaded_and_the_others_serve() {
    bounded(async {
        let cfg = format!("{DEMO_MODEL}\n[[models]]\nname = \"pi0\"\nfamily = \"pi0\"\ncheckpoint = \"hf://lerobot/pi0_libero\"\n");
        let s = Server::with_config(&cfg);
        let c = reqwest::Client::new();
        let mut last = Value::Null;
        for _ in 0..200 {
            let r = c.get(format!("{}/readyz", s.rest)).send().await.unwrap();
            assert_eq!(r.status(), 503);
            last = r.json().await.unwrap();
            if last["models"][0]["state"] == "ready" && last["models"][1]["state"] == "failed" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        assert_eq!(last["models"][1]["state"], "failed", "{last}");
        assert!(last["models"][1]["error"].as_str().unwrap().contains("pi0"), "{last}");
        let mut b = predict_body();
        b["model"] = json!("pi0");
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &b).await;
        assert_eq!(status, 503, "{v}");
        b["model"] = json!("demo");
        assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &b).await.0, 200);
        // Two models: requests must name one.
        let (status, v) = post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!((status, v["error"]["field"].as_str()), (400, Some("model")));
    })
    .await
}

#[tokio::test]
async fn curl_gets_a_chunk() {
    if !have("curl", &["--version"]) {
        vla_testkit::skip("curl request", "curl not installed (apt-get install curl)", vla_testkit::Missing::Installable);
        return;
    }
    bounded(async {
        let s = Server::demo().ready().await;
        let body = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(body.path(), predict_body().to_string()).unwrap();
        let out = tokio::process::Command::new("curl")
            .args(["-sS", "--max-time", "30", "-H", "content-type: application/json", "--data-binary"])
            .arg(format!("@{}", body.path().display()))
            .arg(format!("{}/v1/predict", s.rest))
            .output()
            .await
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["shape"], json!([8, 7]));
    })
    .await
}
