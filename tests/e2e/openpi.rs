//! The openpi-compatible websocket endpoint, driven the way `openpi_client` drives openpi's
//! server: metadata frame first, msgpack-numpy observations (LIBERO keys, uint8 HWC images),
//! answers with `actions` / `policy_timing` / `server_timing`; `/healthz` on the same port;
//! bad input answered as a text frame while the connection keeps serving.

mod common;

use common::*;
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use serde_json::Value as Json;
use tokio_tungstenite::tungstenite::Message;

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// `np.ndarray` as openpi's msgpack_numpy packs it.
fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&n| Value::from(n as u64)).collect())),
    ])
}

fn f32_array(v: &[f32], shape: &[usize]) -> Value {
    ndarray("<f4", shape, v.iter().flat_map(|x| x.to_le_bytes()).collect())
}

fn image(file: &str) -> Value {
    let img = image::open(fixture_dir("pi0").join(file)).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    ndarray("|u1", &[h, w, 3], img.into_raw())
}

fn libero_obs(obs: &Json, extra: Vec<(&str, Value)>) -> Value {
    let state: Vec<f32> = obs["state"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    let mut m = vec![
        (Value::from("observation/image"), image(obs["images"][0].as_str().unwrap())),
        (Value::from("observation/wrist_image"), image(obs["images"][1].as_str().unwrap())),
        (Value::from("observation/state"), f32_array(&state, &[state.len()])),
        (Value::from("prompt"), Value::from(obs["instruction"].as_str().unwrap())),
    ];
    for (k, v) in extra {
        m.retain(|(key, _)| key.as_str() != Some(k));
        m.push((Value::from(k), v));
    }
    Value::Map(m)
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

fn get<'a>(v: &'a Value, k: &str) -> &'a Value {
    let key_is = |key: &Value| key.as_str() == Some(k) || matches!(key, Value::Binary(b) if b == k.as_bytes());
    v.as_map().unwrap().iter().find(|(key, _)| key_is(key)).map(|(_, v)| v).unwrap_or_else(|| panic!("no key {k} in {v}"))
}

/// The `actions` array of an answer as `[[f64]]` JSON.
fn actions(answer: &Value) -> Json {
    let a = get(answer, "actions");
    assert_eq!(get(a, "dtype").as_str(), Some("<f8"));
    let shape: Vec<usize> = get(a, "shape").as_array().unwrap().iter().map(|n| n.as_u64().unwrap() as usize).collect();
    let Value::Binary(data) = get(a, "data") else { panic!("data is not bytes") };
    let flat: Vec<f64> = data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
    assert_eq!(flat.len(), shape[0] * shape[1]);
    serde_json::json!(flat.chunks(shape[1]).collect::<Vec<_>>())
}

async fn binary(ws: &mut Socket) -> Value {
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("expected a binary frame, got {other:?}"),
    }
}

fn server() -> Server {
    let tiny = fixture_dir("pi0").join("tiny");
    Server::with_config_args(
        &format!("[[models]]\nname = \"pi0\"\nfamily = \"pi0\"\ncheckpoint = \"{}\"\n[models.uaor]\nenabled = false\n", tiny.display()),
        &["--openpi-addr", "127.0.0.1:0"],
    )
}

#[tokio::test]
async fn an_openpi_client_gets_the_reference_chunk() {
    bounded(async {
        let s = server().ready().await;
        let openpi = s.openpi.clone().expect("openpi= in the listening line");
        let health = reqwest::get(format!("{openpi}/healthz")).await.unwrap();
        assert_eq!((health.status().as_u16(), health.text().await.unwrap()), (200, "OK\n".to_string()));

        let (mut ws, _) = tokio_tungstenite::connect_async(openpi.replace("http://", "ws://")).await.unwrap();
        let meta = binary(&mut ws).await;
        assert_eq!(get(&meta, "model").as_str(), Some("pi0"));
        assert_eq!(get(&meta, "action_horizon").as_u64(), Some(50));

        let exp = fixture_expected("pi0");
        let obs = &exp["observations"][0];
        let case = |n: &str| obs["cases"].as_array().unwrap().iter().find(|c| c["name"] == n).unwrap().clone();
        let noise = candle_core::Tensor::read_npy(fixture_dir("pi0").join("obs0_noise.npy")).unwrap();
        let noise = noise.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        ws.send(Message::Binary(pack(&libero_obs(obs, vec![("noise", f32_array(&noise, &[50, 32]))])).into())).await.unwrap();
        let first = binary(&mut ws).await;
        assert!(max_rel(&actions(&first), &case("off")["actions"]) < 1e-4);
        assert!(get(get(&first, "policy_timing"), "infer_ms").as_f64().unwrap() > 0.0);

        // Strict request/response on one socket; the second answer reports the first's total.
        ws.send(Message::Binary(pack(&libero_obs(obs, vec![("seed", Value::from(7u64))])).into())).await.unwrap();
        let second = binary(&mut ws).await;
        assert!(max_rel(&actions(&second), &case("seed7")["actions"]) < 1e-4);
        assert!(get(get(&second, "server_timing"), "prev_total_ms").as_f64().unwrap() > 0.0);

        // Bad input: a text frame naming the field (the openpi client raises it), and the
        // connection keeps serving.
        let bad = [
            libero_obs(obs, vec![("observation/image", ndarray("|O", &[1], vec![0]))]),
            libero_obs(obs, vec![("observation/state", f32_array(&[0.0; 3], &[3]))]),
            libero_obs(obs, vec![("observation/wrist_image", ndarray("|u1", &[4, 4, 3], vec![0; 7]))]),
            Value::Array(vec![]),
        ];
        for (i, b) in bad.iter().enumerate() {
            ws.send(Message::Binary(pack(b).into())).await.unwrap();
            match ws.next().await.unwrap().unwrap() {
                Message::Text(t) => {
                    let e: Json = serde_json::from_str(&t).unwrap();
                    assert_eq!(e["error"]["code"], "invalid_argument", "case {i}: {e}");
                    assert!(e["error"]["field"].is_string(), "case {i}: {e}");
                }
                other => panic!("case {i}: expected a text error frame, got {other:?}"),
            }
        }
        ws.send(Message::Binary(pack(&libero_obs(obs, vec![("seed", Value::from(7u64))])).into())).await.unwrap();
        assert_eq!(actions(&binary(&mut ws).await), actions(&second), "same answer after the errors");
        ws.close(None).await.unwrap();
    })
    .await
}

#[tokio::test]
async fn pi0_serves_over_rest_and_grpc_with_a_masked_camera() {
    bounded(async {
        let s = server().ready().await;
        let exp = fixture_expected("pi0");
        let obs = &exp["observations"][0];
        let case = |n: &str| obs["cases"].as_array().unwrap().iter().find(|c| c["name"] == n).unwrap().clone();
        let noise = candle_core::Tensor::read_npy(fixture_dir("pi0").join("obs0_noise.npy")).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let pngs: Vec<Vec<u8>> =
            obs["images"].as_array().unwrap().iter().map(|f| std::fs::read(fixture_dir("pi0").join(f.as_str().unwrap())).unwrap()).collect();
        // Two of three cameras (LIBERO): the right wrist is masked.
        let body = serde_json::json!({
            "instruction": obs["instruction"],
            "images": pngs.iter().map(|p| serde_json::json!({"png": b64(p)})).collect::<Vec<_>>(),
            "proprio": obs["state"], "noise": noise, "uaor": {"enabled": false},
        });
        let (st, r) = post(&reqwest::Client::new(), &format!("{}/v1/predict", s.rest), &body).await;
        assert_eq!(st, 200, "{r}");
        assert_eq!(r["shape"], serde_json::json!([50, 7]));
        assert!(max_rel(&r["actions"], &case("off")["actions"]) < 1e-4);

        let mut g = grpc_client(&s).await;
        let img = |b: &Vec<u8>| pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data: b.clone() })) };
        let o = pb::Observation {
            instruction: obs["instruction"].as_str().unwrap().into(),
            images: pngs.iter().map(img).collect(),
            proprio: obs["state"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect(),
            noise,
            steps: Some(5),
            ..Default::default()
        };
        let c = g.predict(pb::PredictRequest { observation: Some(o) }).await.unwrap().into_inner().chunk.unwrap();
        let rows = serde_json::json!(c.actions.chunks(7).collect::<Vec<_>>());
        assert!(max_rel(&rows, &case("steps5")["actions"]) < 1e-4);
        let info = g.get_model_info(pb::GetModelInfoRequest { name: "pi0".into() }).await.unwrap().into_inner();
        assert_eq!((info.cameras.len(), info.min_images, info.horizon, info.action_dim), (3, 1, 50, 7));
        assert_eq!(info.sampling.unwrap().noise_shape, vec![50, 32]);
    })
    .await
}

fn server_with(limits: &str) -> Server {
    let tiny = fixture_dir("pi0").join("tiny");
    Server::with_config_args(
        &format!("{limits}\n[[models]]\nname = \"pi0\"\nfamily = \"pi0\"\ncheckpoint = \"{}\"\n[models.uaor]\nenabled = false\n", tiny.display()),
        &["--openpi-addr", "127.0.0.1:0"],
    )
}

/// The error of a text frame: (code, field, message).
async fn text_error(ws: &mut Socket, name: &str) -> (String, String, String) {
    match ws.next().await.unwrap().unwrap() {
        Message::Text(t) => {
            let e: Json = serde_json::from_str(&t).unwrap();
            let s = |k: &str| e["error"][k].as_str().unwrap_or_default().to_string();
            (s("code"), s("field"), s("message"))
        }
        other => panic!("{name}: expected a text error frame, got {other:?}"),
    }
}

/// #24 item 8: errors name the openpi keys the client sent (not REST's `instruction`,
/// `proprio[0]`, `images[0].height`), trailing bytes after the msgpack map and non-finite
/// float images are refused, and the socket keeps serving the same answer.
#[tokio::test]
async fn openpi_errors_name_openpi_keys_and_refuse_trailing_bytes_and_non_finite_images() {
    bounded(async {
        let s = server().ready().await;
        let (mut ws, _) = tokio_tungstenite::connect_async(s.openpi.clone().unwrap().replace("http://", "ws://")).await.unwrap();
        binary(&mut ws).await;
        let exp = fixture_expected("pi0");
        let obs = &exp["observations"][0];
        let good = libero_obs(obs, vec![("seed", Value::from(7u64))]);
        ws.send(Message::Binary(pack(&good).into())).await.unwrap();
        let before = actions(&binary(&mut ws).await);
        let f32_image = |v: f32| f32_array(&vec![v; 8 * 8 * 3], &[8, 8, 3]);
        let mut state = obs["state"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect::<Vec<_>>();
        state[2] = f32::NAN;
        let big = ndarray("|u1", &[1145, 1145, 3], vec![0; 1145 * 1145 * 3]);
        let cases: Vec<(&str, Vec<u8>, &str)> = vec![
            ("empty prompt", pack(&libero_obs(obs, vec![("prompt", Value::from(""))])), "prompt"),
            ("NaN state", pack(&libero_obs(obs, vec![("observation/state", f32_array(&state, &[state.len()]))])), "observation/state[2]"),
            ("short state", pack(&libero_obs(obs, vec![("observation/state", f32_array(&[0.0; 3], &[3]))])), "observation/state"),
            ("image over max_image_pixels", pack(&libero_obs(obs, vec![("observation/image", big)])), "observation/image"),
            ("NaN float image", pack(&libero_obs(obs, vec![("observation/wrist_image", f32_image(f32::NAN))])), "observation/wrist_image"),
            ("+Inf float image", pack(&libero_obs(obs, vec![("observation/image", f32_image(f32::INFINITY))])), "observation/image"),
            ("-Inf float image", pack(&libero_obs(obs, vec![("observation/wrist_image", f32_image(f32::NEG_INFINITY))])), "observation/wrist_image"),
            ("trailing bytes", [pack(&good), b"garbage".to_vec()].concat(), "body"),
            ("a second msgpack value", [pack(&good), pack(&Value::from(1))].concat(), "body"),
        ];
        for (name, frame, field) in cases {
            ws.send(Message::Binary(frame.into())).await.unwrap();
            let (code, got, message) = text_error(&mut ws, name).await;
            assert_eq!((code.as_str(), got.as_str()), ("invalid_argument", field), "{name}: {message}");
            assert!(message.starts_with(&format!("{field}:")), "{name}: {message}");
            for rest in ["instruction", "proprio", "images["] {
                assert!(!message.contains(rest), "{name} names the REST field `{rest}`: {message}");
            }
        }
        ws.send(Message::Binary(pack(&good).into())).await.unwrap();
        assert_eq!(actions(&binary(&mut ws).await), before, "same answer after the errors");
        ws.close(None).await.unwrap();
    })
    .await
}

/// #24 item 8: a frame over `max_request_bytes` is answered with close code 1009 and a reason
/// (before: the TCP connection dropped with no close frame), and the endpoint keeps serving.
#[tokio::test]
async fn an_oversized_openpi_frame_is_closed_with_1009_and_a_reason() {
    bounded(async {
        let s = server_with("[limits]\nmax_request_bytes = 1048576").ready().await;
        let url = s.openpi.clone().unwrap().replace("http://", "ws://");
        for size in [2 << 20, 8 << 20] {
            let (ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
            let (mut tx, mut rx) = ws.split();
            let meta = rx.next().await.unwrap().unwrap();
            assert!(matches!(meta, Message::Binary(_)));
            // The server stops reading mid-frame, so the send may never finish: run it aside.
            let sender = tokio::spawn(async move {
                let _ = tx.send(Message::Binary(vec![0x80u8; size].into())).await;
                tx
            });
            let mut close = None;
            for _ in 0..4 {
                match tokio::time::timeout(std::time::Duration::from_secs(10), rx.next()).await {
                    Ok(Some(Ok(Message::Close(c)))) => {
                        close = c;
                        break;
                    }
                    Ok(Some(Ok(_))) => continue,
                    other => panic!("{size} bytes: expected a close frame, got {other:?}"),
                }
            }
            let close = close.unwrap_or_else(|| panic!("{size} bytes: no close frame"));
            assert_eq!(u16::from(close.code), 1009, "{close:?}");
            assert!(close.reason.contains("1048576") && close.reason.contains("max_request_bytes"), "{close:?}");
            sender.abort();
        }
        let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        binary(&mut ws).await;
        let exp = fixture_expected("pi0");
        ws.send(Message::Binary(pack(&libero_obs(&exp["observations"][0], vec![])).into())).await.unwrap();
        actions(&binary(&mut ws).await);
    })
    .await
}

/// Issue 22 on the websocket: every answer carries `uncertainty` (UaOR off here: not
/// computed) and `timeline`; with `timestep` and `delay_steps` the connection joins each chunk
/// to its last one, and a bad knob is a text error while the connection serves on.
#[tokio::test]
async fn openpi_answers_carry_uncertainty_and_join_on_the_connection() {
    bounded(async {
        let s = server().ready().await;
        let openpi = s.openpi.clone().expect("openpi= in the listening line");
        let (mut ws, _) = tokio_tungstenite::connect_async(openpi.replace("http://", "ws://")).await.unwrap();
        binary(&mut ws).await;
        let exp = fixture_expected("pi0");
        let obs = &exp["observations"][0];
        let frame = |t: u64, d: u64| pack(&libero_obs(obs, vec![("timestep", Value::from(t)), ("delay_steps", Value::from(d)), ("seed", Value::from(t))]));
        ws.send(Message::Binary(frame(10, 3).into())).await.unwrap();
        let first = binary(&mut ws).await;
        let u = get(&first, "uncertainty");
        assert_eq!((get(u, "computed").as_bool(), get(&first, "needs_attention").as_bool()), (Some(false), Some(false)));
        assert!(get(u, "mean_entropy").is_nil());
        assert_eq!(get(get(&first, "timeline"), "start_timestep").as_u64(), Some(10));
        ws.send(Message::Binary(frame(20, 3).into())).await.unwrap();
        let second = binary(&mut ws).await;
        let t = get(&second, "timeline");
        assert_eq!((get(t, "frozen_steps").as_u64(), get(t, "join").as_str()), (Some(3), Some("crossfade")));
        let (a, b) = (actions(&first), actions(&second));
        assert_eq!(b.as_array().unwrap()[..3], a.as_array().unwrap()[10..13], "the frozen rows are the committed ones");
        ws.send(Message::Binary(frame(30, 50).into())).await.unwrap();
        let (code, field, _) = text_error(&mut ws, "delay past the horizon").await;
        assert_eq!((code.as_str(), field.as_str()), ("invalid_argument", "delay_steps"));
        ws.send(Message::Binary(frame(40, 3).into())).await.unwrap();
        assert_eq!(get(get(&binary(&mut ws).await, "timeline"), "start_timestep").as_u64(), Some(40));
    })
    .await
}
