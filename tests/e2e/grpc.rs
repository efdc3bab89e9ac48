//! gRPC end to end: tonic client, health, reflection, sessions, the CLI's `--server` mode
//! and the Python grpcio client.

mod common;

use std::time::Duration;

use common::*;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

fn chunk_bits(c: &pb::ActionChunk) -> Vec<u64> {
    c.actions.iter().map(|a| a.to_bits()).collect()
}

#[tokio::test]
async fn grpc_predict_matches_rest_bit_for_bit() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let chunk = g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.unwrap().into_inner().chunk.unwrap();
        assert_eq!(chunk.shape, vec![8, 7]);
        assert_eq!(chunk.model, "demo");
        let trace = chunk.trace.as_ref().unwrap();
        assert_eq!(trace.layers.len(), 4);
        assert!(trace.layers.iter().all(|l| l.entropy.is_some()));
        let t = chunk.timing.unwrap();
        assert!(t.total_ms >= t.model_ms && t.model_ms > 0.0 && t.batch_size == 1, "{t:?}");
        let (status, rest) = post(&reqwest::Client::new(), &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200);
        assert_eq!(chunk_bits(&chunk), action_bits(&rest));
    })
    .await
}

#[tokio::test]
async fn a_session_of_20_steps_answers_each_in_order() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let frames: Vec<pb::Observation> = (0..20u64)
            .map(|t| {
                let mut o = observation(t);
                o.proprio = proprio(t as f32 * 0.01);
                o.timestamp = 1000.0 + t as f64 * 0.05;
                o
            })
            .collect();
        let mut out = g.session(tokio_stream::iter(frames)).await.unwrap().into_inner();
        let mut seen = Vec::new();
        while let Some(c) = out.next().await {
            let c = c.unwrap();
            assert_eq!(c.shape, vec![8, 7]);
            assert_eq!(c.timestamp, 1000.0 + c.timestep as f64 * 0.05);
            seen.push((c.timestep, chunk_bits(&c)));
        }
        assert_eq!(seen.iter().map(|s| s.0).collect::<Vec<_>>(), (0..20).collect::<Vec<_>>());
        // Each step saw its own proprio.
        assert_ne!(seen[0].1, seen[19].1);
    })
    .await
}

#[tokio::test]
async fn list_models_and_model_info_describe_the_inputs() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let models = g.list_models(pb::ListModelsRequest {}).await.unwrap().into_inner().models;
        assert_eq!(models.len(), 1);
        let info = g.get_model_info(pb::GetModelInfoRequest { name: "demo".into() }).await.unwrap().into_inner();
        assert_eq!(info, models[0]);
        assert_eq!(info.state, pb::ModelState::Ready as i32);
        assert_eq!((info.family.as_str(), info.image_size, info.proprio_dim, info.action_dim, info.horizon), ("openvla-oft", 224, Some(8), 7, 8));
        assert_eq!(info.cameras, vec!["primary", "wrist"]);
        let u = info.default_uaor.unwrap();
        assert!(u.enabled && (u.gamma - 0.8).abs() < 1e-6 && (u.alpha - 0.05).abs() < 1e-6 && u.trigger == pb::Trigger::Entropy as i32);
        let err = g.get_model_info(pb::GetModelInfoRequest { name: "nope".into() }).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::NotFound);
    })
    .await
}

#[tokio::test]
async fn health_and_reflection_list_the_services() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    bounded(async {
        let s = Server::demo().ready().await;
        let channel = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.unwrap();
        let mut health = HealthClient::new(channel.clone());
        for service in ["", "vla.v1.PolicyService"] {
            let mut status = 0;
            for _ in 0..50 {
                status = health.check(HealthCheckRequest { service: service.into() }).await.unwrap().into_inner().status;
                if status == 1 {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            assert_eq!(status, 1, "`{service}` is not SERVING");
        }
        let mut refl = ServerReflectionClient::new(channel);
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
        let mut resp = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        let msg = resp.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else { panic!("unexpected {msg:?}") };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in ["vla.v1.PolicyService", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == want), "{names:?}");
        }
        // The schema itself is served (grpcurl describes with no proto file).
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::FileContainingSymbol("vla.v1.PolicyService".into())) };
        let mut resp = refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
        let msg = resp.next().await.unwrap().unwrap();
        assert!(matches!(msg.message_response, Some(MessageResponse::FileDescriptorResponse(ref f)) if !f.file_descriptor_proto.is_empty()), "{msg:?}");
    })
    .await
}

#[tokio::test]
async fn grpc_errors_carry_the_matching_codes() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let mut o = observation(0);
        o.proprio.pop();
        let e = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("proprio"), "{}", e.message());
        assert_eq!(e.metadata().get("vla-error-field").and_then(|v| v.to_str().ok()), Some("proprio"));
        let mut o = observation(0);
        o.uaor = Some(pb::UaorOverrides { alpha: Some(f32::NAN), ..Default::default() });
        let e = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err();
        assert_eq!((e.code(), e.metadata().get("vla-error-field").and_then(|v| v.to_str().ok())), (tonic::Code::InvalidArgument, Some("uaor.alpha")));
        let mut o = observation(0);
        o.model = "nope".into();
        assert_eq!(g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err().code(), tonic::Code::NotFound);
        assert_eq!(g.predict(pb::PredictRequest { observation: None }).await.unwrap_err().code(), tonic::Code::InvalidArgument);
        let mut o = observation(0);
        o.images[0] = pb::Image { data: Some(pb::image::Data::Raw(pb::RawImage { data: vec![0; 10], height: 224, width: 224, channels: 3 })) };
        let e = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap_err();
        assert!(e.message().contains("images[0].raw"), "{}", e.message());
        // A bad frame in a session is answered in the stream with the same code's name.
        let mut bad = observation(1);
        bad.instruction.clear();
        let mut out = g.session(tokio_stream::iter(vec![observation(0), bad])).await.unwrap().into_inner();
        assert!(out.next().await.unwrap().unwrap().error.is_none());
        assert_eq!(out.next().await.unwrap().unwrap().error.map(|e| e.code), Some("invalid_argument".to_string()));
        // And the server still answers.
        assert!(g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.is_ok());
    })
    .await
}

#[tokio::test]
async fn a_caller_that_goes_away_is_not_computed() {
    bounded(async {
        // The first request holds the batcher 300 ms; the second is abandoned meanwhile.
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 300").ready().await;
        let mut g = grpc_client(&s).await;
        let mut g2 = g.clone();
        let first = tokio::spawn(async move { g2.predict(pb::PredictRequest { observation: Some(observation(0)) }).await });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut other = observation(1);
        other.instruction = "open the drawer".into();
        let abandoned = tokio::time::timeout(Duration::from_millis(50), g.predict(pb::PredictRequest { observation: Some(other) })).await;
        assert!(abandoned.is_err(), "should still be waiting");
        assert!(first.await.unwrap().is_ok());
        let c = reqwest::Client::new();
        let want = "vla_dropped_total{model=\"demo\",reason=\"cancelled\"} 1";
        let mut text = String::new();
        for _ in 0..100 {
            text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
            if text.contains(want) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(text.contains(want), "{text}");
        assert!(text.contains("vla_batch_size_count{model=\"demo\"} 1"), "only the first was computed:\n{text}");
    })
    .await
}

#[tokio::test]
async fn a_client_deadline_answers_deadline_exceeded() {
    bounded(async {
        // A lone request waits 1 s for batch-mates; the 150 ms deadline passes first.
        let s = Server::demo_with("[limits]\nmax_batch = 2\nbatch_wait_ms = 1000").ready().await;
        let mut g = grpc_client(&s).await;
        let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
        req.set_timeout(Duration::from_millis(150));
        let started = std::time::Instant::now();
        let e = g.predict(req).await.unwrap_err();
        assert!(started.elapsed() < Duration::from_millis(800), "answered after {:?}", started.elapsed());
        // The server answers DEADLINE_EXCEEDED just before the deadline; tonic's client may
        // give up first on its own clock and report CANCELLED.
        assert!(matches!(e.code(), tonic::Code::DeadlineExceeded | tonic::Code::Cancelled), "{e:?}");
        let c = reqwest::Client::new();
        // Whoever answered, the server skipped it before compute.
        let want = "vla_dropped_total{model=\"demo\",reason=\"deadline\"} 1";
        let mut text = String::new();
        for _ in 0..100 {
            text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
            if text.contains(want) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(text.contains(want), "{text}");
        assert!(!text.contains("vla_batch_size_count"), "nothing was computed:\n{text}");
        assert!(g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.is_ok());
    })
    .await
}

/// `predict` offline, `predict --server` and REST `/v1/predict` go through one request
/// decoder and one override type: for the same input they give bit-identical actions and
/// traces, and the two CLI modes print the same bytes.
#[tokio::test]
async fn predict_offline_over_grpc_and_over_rest_give_identical_answers() {
    bounded(async {
        let s = Server::demo().ready().await;
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
        let (png_a, png_b) = (png(224, 224, 1), png(224, 224, 2));
        std::fs::write(&a, &png_a).unwrap();
        std::fs::write(&b, &png_b).unwrap();
        let proprio = "0,0.1,-0.2,0.3,0,0,0.5,-0.5";
        let common: Vec<String> = ["--instruction", INSTRUCTION, "--image"]
            .iter()
            .map(|s| s.to_string())
            .chain([a.display().to_string(), "--image".into(), b.display().to_string(), "--proprio".into(), proprio.into()])
            .collect();
        // The flags, and the same request as REST fields (`None`: the table output, CLI only).
        let cases: [(&[&str], Option<Value>); 5] = [
            (&["--json"], Some(json!({}))),
            (&["--json", "--trace", "--gamma", "0.3"], Some(json!({"trace": true, "uaor": {"gamma": 0.3}}))),
            (&["--json", "--trace", "--uaor", "off"], Some(json!({"trace": true, "uaor": {"enabled": false}}))),
            (&["--uaor", "off"], None),
            (&["--json", "--trace", "--trigger", "random", "--seed", "3"], Some(json!({"trace": true, "seed": 3, "uaor": {"trigger": "random"}}))),
        ];
        let http = reqwest::Client::new();
        for (extra, rest_fields) in cases {
            let run = |mode: Vec<String>| {
                let mut cmd = std::process::Command::new(BIN);
                cmd.arg("predict").args(&mode).args(&common).args(extra).env("RUST_LOG", "error");
                cmd.output().unwrap()
            };
            // The server sends only actions inside the declared bounds (clipped by default).
            let offline = run(vec!["--checkpoint".into(), s.demo_checkpoint().display().to_string(), "--action-safety".into(), "clip".into()]);
            let remote = run(vec!["--server".into(), s.grpc.clone()]);
            assert!(
                offline.status.success() && remote.status.success(),
                "{}\n{}",
                String::from_utf8_lossy(&offline.stderr),
                String::from_utf8_lossy(&remote.stderr)
            );
            assert!(!offline.stdout.is_empty());
            assert_eq!(String::from_utf8_lossy(&remote.stdout), String::from_utf8_lossy(&offline.stdout), "flags {extra:?}");
            let Some(fields) = rest_fields else { continue };
            let mut body = json!({
                "instruction": INSTRUCTION,
                "images": [{"png": b64(&png_a)}, {"png": b64(&png_b)}],
                "proprio": proprio.split(',').map(|v| v.parse::<f64>().unwrap()).collect::<Vec<_>>(),
            });
            for (k, v) in fields.as_object().unwrap() {
                body[k] = v.clone();
            }
            let (status, rest) = post(&http, &format!("{}/v1/predict", s.rest), &body).await;
            assert_eq!(status, 200, "{rest}");
            let cli: Value = serde_json::from_slice(&offline.stdout).unwrap();
            assert_eq!(action_bits(&rest), action_bits(&cli), "REST vs offline actions, flags {extra:?}");
            assert_eq!(rest.get("trace"), cli.get("trace"), "REST vs offline trace, flags {extra:?}");
        }
        let bad = std::process::Command::new(BIN).args(["predict", "--server", &s.grpc]).args(&common).args(["--gamma", "7"]).output().unwrap();
        assert!(!bad.status.success());
        assert!(String::from_utf8_lossy(&bad.stderr).contains("uaor.gamma"), "{}", String::from_utf8_lossy(&bad.stderr));
        let bad =
            std::process::Command::new(BIN).args(["predict", "--checkpoint"]).arg(s.demo_checkpoint()).args(&common).args(["--gamma", "7"]).output().unwrap();
        assert!(!bad.status.success());
        assert!(String::from_utf8_lossy(&bad.stderr).contains("--gamma (uaor.gamma)"), "offline names the flag: {}", String::from_utf8_lossy(&bad.stderr));
    })
    .await
}

/// `predict --server` at the REST port, or at a REST URL, says so and names the gRPC address.
#[tokio::test]
async fn predict_server_at_the_rest_port_names_the_grpc_address() {
    bounded(async {
        let s = Server::demo().ready().await;
        let fixtures = repo_root().join("tests/fixtures/openvla-oft");
        let run = |server: String| {
            let out = std::process::Command::new(BIN)
                .args(["predict", "--server", &server, "--instruction", INSTRUCTION, "--proprio", "0,0,0,0,0,0,0,0", "--image"])
                .arg(fixtures.join("obs0_primary.png"))
                .arg("--image")
                .arg(fixtures.join("obs0_wrist.png"))
                .output()
                .unwrap();
            assert!(!out.status.success(), "{server}");
            String::from_utf8_lossy(&out.stderr).into_owned()
        };
        let err = run(s.rest.clone());
        assert!(err.contains("REST port") && err.contains("grpc_addr") && !err.contains("compression flag: 123\n"), "{err}");
        let err = run(format!("{}/v1/predict", s.rest));
        assert!(err.contains("`/v1/predict` is a REST path") && err.contains("grpc_addr"), "{err}");
        // The right address still works.
        assert!(std::process::Command::new(BIN)
            .args(["predict", "--server", &s.grpc, "--instruction", INSTRUCTION, "--proprio", "0,0,0,0,0,0,0,0", "--image"])
            .arg(fixtures.join("obs0_primary.png"))
            .arg("--image")
            .arg(fixtures.join("obs0_wrist.png"))
            .output()
            .unwrap()
            .status
            .success());
    })
    .await
}

/// `clients/python/vla_client.py ARGS` against a demo server: (exit ok, stdout JSON, stderr),
/// or `None` (a recorded skip) without grpcio.
async fn python_client(check: &str, args: &[&str]) -> Option<(bool, Value, String)> {
    if !have("python3", &["-c", "import grpc, grpc_tools"]) {
        vla_testkit::skip(check, "python3 grpcio/grpcio-tools not installed (pip install grpcio grpcio-tools)", vla_testkit::Missing::Installable);
        return None;
    }
    let s = Server::demo().ready().await;
    let script = repo_root().join("clients/python/vla_client.py");
    let server = s.grpc.trim_start_matches("http://").to_string();
    let out = tokio::process::Command::new("python3").arg(script).args(["--server", &server]).args(args).output().await.unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    Some((out.status.success(), serde_json::from_slice(&out.stdout).unwrap_or(Value::Null), stderr))
}

#[tokio::test]
async fn the_python_grpcio_client_runs_a_control_loop() {
    bounded(async {
        let Some((ok, v, stderr)) = python_client("Python client control loop", &["--steps", "5"]).await else { return };
        assert!(ok, "{stderr}");
        assert_eq!(v["steps"], 5);
        assert_eq!(v["in_order"], true);
        assert_eq!(v["shapes"], json!([[8, 7]]));
    })
    .await
}

/// #24 item 8: a bad frame (NaN proprio, unknown model, empty instruction) is answered in the
/// stream with `error` naming code and field, and the frames after it are served with exactly
/// the actions a unary Predict gives for them.
#[tokio::test]
async fn a_bad_frame_in_a_session_is_answered_in_the_stream_and_the_session_goes_on() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let good = |t: u64| {
            let mut o = observation(t);
            o.proprio = proprio(t as f32 * 0.01);
            o
        };
        let mut nan = good(1);
        nan.proprio[3] = f32::NAN;
        let mut unknown = good(2);
        unknown.model = "nope".into();
        let mut empty = good(4);
        empty.instruction.clear();
        let frames = vec![good(0), nan, unknown, good(3), empty, good(5)];
        let want_errors = [(1, "invalid_argument", "proprio[3]"), (2, "not_found", "model"), (4, "invalid_argument", "instruction")];
        let mut out = g.session(tokio_stream::iter(frames)).await.unwrap().into_inner();
        let mut chunks = Vec::new();
        for _ in 0..10 {
            match out.next().await {
                Some(c) => chunks.push(c.unwrap_or_else(|e| panic!("the stream ended with {e:?} after {} chunks", chunks.len()))),
                None => break,
            }
        }
        assert_eq!(chunks.iter().map(|c| c.timestep).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4, 5], "one answer per frame, in order");
        for (t, code, field) in want_errors {
            let c = &chunks[t as usize];
            let e = c.error.as_ref().unwrap_or_else(|| panic!("frame {t} has no error: {c:?}"));
            assert_eq!((e.code.as_str(), e.field.as_str()), (code, field), "frame {t}: {e:?}");
            assert!(e.message.contains(field), "frame {t}: {}", e.message);
            assert!(c.actions.is_empty() && c.shape.is_empty(), "frame {t} carries no actions: {c:?}");
        }
        for t in [0u64, 3, 5] {
            let c = &chunks[t as usize];
            assert!(c.error.is_none(), "frame {t}: {:?}", c.error);
            let unary = g.predict(pb::PredictRequest { observation: Some(good(t)) }).await.unwrap().into_inner().chunk.unwrap();
            assert_eq!(chunk_bits(c), chunk_bits(&unary), "frame {t} after the bad ones");
        }
    })
    .await
}

#[tokio::test]
async fn the_python_client_reports_a_bad_frame_and_carries_on() {
    bounded(async {
        let Some((ok, v, stderr)) = python_client("Python client bad frame", &["--steps", "4", "--bad-frame", "1"]).await else { return };
        assert!(ok, "{stderr}");
        assert_eq!((v["steps"].as_u64(), v["in_order"].as_bool()), (Some(4), Some(true)), "{v}");
        assert_eq!(v["errors"].as_array().map(|e| e.len()), Some(1), "{v}");
        let e = &v["errors"][0];
        assert_eq!((e["timestep"].as_u64(), e["code"].as_str(), e["field"].as_str()), (Some(1), Some("invalid_argument"), Some("proprio[0]")), "{v}");
        assert!(stderr.contains("frame 1: invalid_argument: proprio[0]"), "{stderr}");
    })
    .await
}
