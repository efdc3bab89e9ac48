//! The bad-input suite: malformed and hostile requests over REST (`/v1/predict`, `/act`) and
//! gRPC. Each gets the right status and a message naming the field, and after each the server
//! answers the next valid request with exactly the actions it gave before.

mod common;

use common::*;
use serde_json::{json, Value};

/// What a bad request must be answered with.
struct Want {
    status: u16,
    code: &'static str,
    /// The field the error names (`error.field`, and in the message).
    field: Option<&'static str>,
}

const fn want(status: u16, code: &'static str, field: &'static str) -> Want {
    Want { status, code, field: Some(field) }
}

const fn bad(field: &'static str) -> Want {
    want(400, "invalid_argument", field)
}

enum Req {
    Json(Value),
    Bytes(Vec<u8>),
}

fn with(f: impl FnOnce(&mut Value)) -> Req {
    let mut b = predict_body();
    f(&mut b);
    Req::Json(b)
}

fn png_bytes() -> Vec<u8> {
    png(224, 224, 1)
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 90]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// A PNG whose header claims `w`×`h` but which carries a 1×1 image's data.
fn png_lying_about_its_size(w: u32, h: u32) -> Vec<u8> {
    let mut p = png(1, 1, 0);
    // IHDR data starts at byte 16: width, height (big endian); then fix the chunk's CRC.
    p[16..20].copy_from_slice(&w.to_be_bytes());
    p[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = vla_testkit::crc32(&p[12..29]);
    p[29..33].copy_from_slice(&crc.to_be_bytes());
    p
}

fn rest_cases() -> Vec<(&'static str, Req, Want)> {
    let truncated_png = png_bytes()[..300].to_vec();
    let full_jpeg = jpeg(224, 224);
    let truncated_jpeg = full_jpeg[..full_jpeg.len() / 2].to_vec();
    vec![
        ("malformed JSON", Req::Bytes(b"{\"instruction\": \"go\", ".to_vec()), bad("body")),
        ("not an object", Req::Bytes(b"[1, 2, 3]".to_vec()), bad("body")),
        ("empty body", Req::Bytes(Vec::new()), bad("body")),
        ("bad base64", with(|b| b["images"][0] = json!({"png": "***not base64***"})), bad("images[0].png")),
        ("not a PNG", with(|b| b["images"][1] = json!({"png": b64(b"definitely not a png")})), bad("images[1]")),
        ("truncated PNG", with(|b| b["images"][0] = json!({"png": b64(&truncated_png)})), bad("images[0]")),
        ("JPEG sent as PNG", with(|b| b["images"][0] = json!({"png": b64(&full_jpeg)})), bad("images[0]")),
        ("truncated JPEG", with(|b| b["images"][0] = json!({"jpeg": b64(&truncated_jpeg)})), bad("images[0]")),
        ("PNG header claiming 100000x100000", with(|b| b["images"][0] = json!({"png": b64(&png_lying_about_its_size(100_000, 100_000))})), bad("images[0]")),
        (
            "PNG header claiming 4096x4096 without the data",
            with(|b| b["images"][0] = json!({"png": b64(&png_lying_about_its_size(4096, 4096))})),
            bad("images[0]"),
        ),
        ("two formats in one image", with(|b| b["images"][0] = json!({"png": b64(&png_bytes()), "jpeg": b64(&full_jpeg)})), bad("images[0]")),
        (
            "one image for two cameras",
            with(|b| {
                b["images"].as_array_mut().unwrap().pop();
            }),
            bad("images"),
        ),
        ("three images for two cameras", with(|b| b["images"].as_array_mut().unwrap().push(json!({"png": b64(&png_bytes())}))), bad("images")),
        (
            "raw pixels of the wrong length",
            with(|b| b["images"][0] = json!({"raw": b64(&[0u8; 100]), "height": 224, "width": 224, "channels": 3})),
            bad("images[0].raw"),
        ),
        (
            "raw image wider than the limit",
            with(|b| b["images"][0] = json!({"raw": b64(&[0u8; 30]), "height": 1, "width": 10_000, "channels": 3})),
            bad("images[0].height"),
        ),
        (
            "raw image claiming 2^32 x 2^32",
            with(|b| b["images"][0] = json!({"raw": b64(&[0u8; 3]), "height": 1u64 << 32, "width": 1u64 << 32, "channels": 3})),
            bad("images[0].height"),
        ),
        ("raw image of 0 rows", with(|b| b["images"][0] = json!({"raw": "", "height": 0, "width": 224, "channels": 3})), bad("images[0].height")),
        (
            "raw image with 4 channels",
            with(|b| b["images"][0] = json!({"raw": b64(&[0u8; 16]), "height": 2, "width": 2, "channels": 4})),
            bad("images[0].channels"),
        ),
        ("raw image without its height", with(|b| b["images"][0] = json!({"raw": b64(&[0u8; 12]), "width": 2})), bad("images[0].height")),
        ("proprio overflowing f32 (Inf)", with(|b| b["proprio"][2] = json!(1e39)), bad("proprio[2]")),
        ("proprio past f64", Req::Bytes(predict_body().to_string().replacen("\"proprio\":[", "\"proprio\":[1e400,", 1).into_bytes()), bad("proprio[0]")),
        ("proprio as a string NaN", with(|b| b["proprio"][0] = json!("NaN")), bad("proprio[0]")),
        ("proprio too short", with(|b| b["proprio"] = json!([0.0, 0.0, 0.0])), bad("proprio")),
        ("proprio too long", with(|b| b["proprio"] = json!(vec![0.0; 9])), bad("proprio")),
        ("proprio of 100000 values", with(|b| b["proprio"] = json!(vec![0.0; 100_000])), bad("proprio")),
        (
            "proprio missing",
            with(|b| {
                b.as_object_mut().unwrap().remove("proprio");
            }),
            bad("proprio"),
        ),
        ("empty instruction", with(|b| b["instruction"] = json!("")), bad("instruction")),
        ("blank instruction", with(|b| b["instruction"] = json!(" \t\n")), bad("instruction")),
        ("1 MB instruction", with(|b| b["instruction"] = json!("a".repeat(1 << 20))), bad("instruction")),
        (
            "instruction missing",
            with(|b| {
                b.as_object_mut().unwrap().remove("instruction");
            }),
            bad("instruction"),
        ),
        (
            "images missing",
            with(|b| {
                b.as_object_mut().unwrap().remove("images");
            }),
            bad("images"),
        ),
        ("instruction of the wrong type", with(|b| b["instruction"] = json!(42)), bad("instruction")),
        ("images of the wrong type", with(|b| b["images"] = json!({"png": "x"})), bad("images")),
        ("trace of the wrong type", with(|b| b["trace"] = json!("yes")), bad("trace")),
        ("negative seed", with(|b| b["seed"] = json!(-1)), bad("seed")),
        ("unknown field", with(|b| b["colour"] = json!("red")), bad("colour")),
        ("gamma above 1", with(|b| b["uaor"] = json!({"gamma": 1.5})), bad("uaor.gamma")),
        ("gamma below 0", with(|b| b["uaor"] = json!({"gamma": -0.01})), bad("uaor.gamma")),
        ("alpha above 1", with(|b| b["uaor"] = json!({"alpha": 2.0})), bad("uaor.alpha")),
        ("alpha as NaN", with(|b| b["uaor"] = json!({"alpha": "NaN"})), bad("uaor.alpha")),
        ("unknown trigger", with(|b| b["uaor"] = json!({"trigger": "sometimes"})), bad("uaor.trigger")),
        ("unknown uaor key", with(|b| b["uaor"] = json!({"gama": 0.5})), bad("uaor.gama")),
        ("unknown model", with(|b| b["model"] = json!("nope")), want(404, "not_found", "model")),
    ]
}

fn field_of(v: &Value) -> Option<&str> {
    v["error"]["field"].as_str()
}

/// Checks one answer against what it should be.
fn check(name: &str, status: u16, v: &Value, w: &Want) {
    assert_eq!(status, w.status, "{name}: {v}");
    assert_eq!(v["error"]["code"], w.code, "{name}: {v}");
    assert!(v.get("actions").is_none(), "{name}: {v}");
    if let Some(f) = w.field {
        assert_eq!(field_of(v), Some(f), "{name}: {v}");
        assert!(v["error"]["message"].as_str().unwrap_or("").contains(f), "{name}: the message does not name `{f}`: {v}");
    }
}

async fn send(c: &reqwest::Client, url: &str, req: &Req) -> (u16, Value) {
    match req {
        Req::Json(v) => post(c, url, v).await,
        Req::Bytes(b) => {
            let r = c.post(url).header("content-type", "application/json").body(b.clone()).send().await.unwrap();
            let status = r.status().as_u16();
            let text = r.text().await.unwrap();
            (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
        }
    }
}

#[tokio::test]
async fn rest_predict_refuses_each_bad_request_and_keeps_serving_the_same_answer() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let (status, before) = post(&c, &url, &predict_body()).await;
        assert_eq!(status, 200, "{before}");
        let cases = rest_cases();
        assert!(cases.len() >= 40, "{} REST cases", cases.len());
        for (name, req, w) in &cases {
            let (status, v) = send(&c, &url, req).await;
            check(name, status, &v, w);
            let (status, after) = post(&c, &url, &predict_body()).await;
            assert_eq!(status, 200, "after {name}: {after}");
            assert_eq!(action_bits(&after), action_bits(&before), "after {name}: the answer changed");
        }
        // A bad deadline header is the client's error too.
        let r = c.post(&url).header("x-deadline-ms", "soon").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 400);
        let v: Value = r.json().await.unwrap();
        assert_eq!(field_of(&v), Some("x-deadline-ms"), "{v}");
        // Unknown routes are JSON 404s.
        let (status, v) = post(&c, &format!("{}/v2/predict", s.rest), &predict_body()).await;
        assert_eq!((status, v["error"]["code"].as_str()), (404, Some("not_found")));
        // Every failure was counted; none was an internal error.
        let text = c.get(format!("{}/metrics", s.rest)).send().await.unwrap().text().await.unwrap();
        assert!(!text.contains("code=\"internal\""), "{text}");
    })
    .await
}

fn numpy(data: &[u8], dtype: &str, shape: &[u64]) -> Value {
    json!({"__numpy__": b64(data), "dtype": dtype, "shape": shape})
}

fn act_obs() -> Value {
    json!({
        "full_image": numpy(&raw(224, 224, 1), "|u1", &[224, 224, 3]),
        "wrist_image": numpy(&raw(224, 224, 2), "|u1", &[224, 224, 3]),
        "state": proprio(0.0),
        "instruction": INSTRUCTION,
    })
}

fn act_with(f: impl FnOnce(&mut Value)) -> Req {
    let mut b = act_obs();
    f(&mut b);
    Req::Json(b)
}

fn act_cases() -> Vec<(&'static str, Req, Want)> {
    let f8 = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    vec![
        ("malformed JSON", Req::Bytes(b"{\"full_image\": ".to_vec()), bad("body")),
        ("a list, not an object", Req::Bytes(b"[]".to_vec()), bad("body")),
        ("image dtype float", act_with(|b| b["full_image"] = numpy(&[0u8; 8], "<f8", &[1, 1, 1])), bad("full_image.dtype")),
        ("unknown dtype", act_with(|b| b["full_image"] = numpy(&[0u8; 2], "<i2", &[1])), bad("full_image.dtype")),
        ("bytes not matching the shape", act_with(|b| b["full_image"] = numpy(&[0u8; 100], "|u1", &[224, 224, 3])), bad("full_image")),
        ("shape overflowing usize", act_with(|b| b["full_image"] = numpy(&[0u8; 3], "|u1", &[1 << 40, 1 << 40, 3])), bad("full_image")),
        ("shape of the wrong rank", act_with(|b| b["full_image"] = numpy(&[0u8; 24], "|u1", &[2, 2, 2, 3])), bad("full_image.shape")),
        ("shape with negative dims", act_with(|b| b["full_image"]["shape"] = json!([-224, 224, 3])), bad("full_image.shape")),
        ("bad base64", act_with(|b| b["full_image"]["__numpy__"] = json!("@@@")), bad("full_image.__numpy__")),
        (
            "full_image missing",
            act_with(|b| {
                b.as_object_mut().unwrap().remove("full_image");
            }),
            bad("full_image"),
        ),
        ("wrist image not an array", act_with(|b| b["wrist_image"] = json!("pixels")), bad("wrist_image")),
        ("state with NaN", act_with(|b| b["state"] = numpy(&f8(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), "<f8", &[8])), bad("state[1]")),
        ("state of the wrong length", act_with(|b| b["state"] = json!([0.0, 1.0])), bad("state")),
        ("state of strings", act_with(|b| b["state"] = json!(["a"])), bad("state")),
        ("instruction not a string", act_with(|b| b["instruction"] = json!(["go"])), bad("instruction")),
        ("encoded, not JSON", Req::Json(json!({"encoded": "{not json"})), bad("encoded")),
    ]
}

#[tokio::test]
async fn act_refuses_bad_json_numpy_with_4xx_and_keeps_serving_the_same_answer() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/act", s.rest);
        let (status, before) = post(&c, &url, &act_obs()).await;
        assert_eq!(status, 200, "{before}");
        for (name, req, w) in &act_cases() {
            let (status, v) = send(&c, &url, req).await;
            check(name, status, &v, w);
            let (status, after) = post(&c, &url, &act_obs()).await;
            assert_eq!((status, &after), (200, &before), "after {name}");
        }
        let (status, v) = post(&c, &format!("{url}?model=nope"), &act_obs()).await;
        check("unknown model", status, &v, &want(404, "not_found", "model"));
    })
    .await
}

fn obs_with(f: impl FnOnce(&mut pb::Observation)) -> pb::Observation {
    let mut o = observation(0);
    f(&mut o);
    o
}

fn encoded(format: pb::ImageFormat, data: Vec<u8>) -> pb::Image {
    pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: format as i32, data })) }
}

fn raw_image(data: Vec<u8>, height: u32, width: u32, channels: u32) -> pb::Image {
    pb::Image { data: Some(pb::image::Data::Raw(pb::RawImage { data, height, width, channels })) }
}

fn grpc_cases() -> Vec<(&'static str, pb::Observation, tonic::Code, &'static str)> {
    use tonic::Code::{InvalidArgument, NotFound};
    let png_data = png_bytes();
    vec![
        ("undecodable image", obs_with(|o| o.images[0] = encoded(pb::ImageFormat::Unspecified, b"garbage".to_vec())), InvalidArgument, "images[0]"),
        ("truncated PNG", obs_with(|o| o.images[1] = encoded(pb::ImageFormat::Png, png_data[..200].to_vec())), InvalidArgument, "images[1]"),
        (
            "unknown image format",
            obs_with(|o| {
                if let Some(pb::image::Data::Encoded(e)) = &mut o.images[0].data {
                    e.format = 77;
                }
            }),
            InvalidArgument,
            "images[0].format",
        ),
        ("image with no data", obs_with(|o| o.images[0] = pb::Image { data: None }), InvalidArgument, "images[0]"),
        ("raw pixels of the wrong length", obs_with(|o| o.images[0] = raw_image(vec![0; 10], 224, 224, 3)), InvalidArgument, "images[0].raw"),
        ("raw image claiming 2^32-1 squared", obs_with(|o| o.images[0] = raw_image(vec![0; 3], u32::MAX, u32::MAX, 3)), InvalidArgument, "images[0].height"),
        ("raw image with 2 channels", obs_with(|o| o.images[0] = raw_image(vec![0; 8], 2, 2, 2)), InvalidArgument, "images[0].channels"),
        ("no images", obs_with(|o| o.images.clear()), InvalidArgument, "images"),
        ("proprio with NaN", obs_with(|o| o.proprio[4] = f32::NAN), InvalidArgument, "proprio[4]"),
        ("proprio with Inf", obs_with(|o| o.proprio[0] = f32::NEG_INFINITY), InvalidArgument, "proprio[0]"),
        ("proprio too long", obs_with(|o| o.proprio = vec![0.0; 64]), InvalidArgument, "proprio"),
        ("empty instruction", obs_with(|o| o.instruction.clear()), InvalidArgument, "instruction"),
        ("1 MB instruction", obs_with(|o| o.instruction = "b".repeat(1 << 20)), InvalidArgument, "instruction"),
        ("gamma NaN", obs_with(|o| o.uaor = Some(pb::UaorOverrides { gamma: Some(f32::NAN), ..Default::default() })), InvalidArgument, "uaor.gamma"),
        ("alpha above 1", obs_with(|o| o.uaor = Some(pb::UaorOverrides { alpha: Some(1.01), ..Default::default() })), InvalidArgument, "uaor.alpha"),
        ("unknown trigger", obs_with(|o| o.uaor = Some(pb::UaorOverrides { trigger: Some(99), ..Default::default() })), InvalidArgument, "uaor.trigger"),
        ("unknown model", obs_with(|o| o.model = "nope".into()), NotFound, "model"),
    ]
}

/// The REST name of a gRPC code (`FrameError.code` uses it).
fn rest_code(code: tonic::Code) -> &'static str {
    match code {
        tonic::Code::NotFound => "not_found",
        _ => "invalid_argument",
    }
}

fn grpc_field(s: &tonic::Status) -> Option<&str> {
    s.metadata().get("vla-error-field").and_then(|v| v.to_str().ok())
}

#[tokio::test]
async fn grpc_refuses_each_bad_observation_and_keeps_serving_the_same_answer() {
    bounded(async {
        let s = Server::demo().ready().await;
        let mut g = grpc_client(&s).await;
        let predict = |o: pb::Observation| pb::PredictRequest { observation: Some(o) };
        let before = g.predict(predict(observation(0))).await.unwrap().into_inner().chunk.unwrap().actions;
        for (name, obs, code, field) in grpc_cases() {
            let e = g.predict(predict(obs.clone())).await.expect_err(name);
            assert_eq!(e.code(), code, "{name}: {e:?}");
            assert_eq!(grpc_field(&e), Some(field), "{name}: {e:?}");
            assert!(e.message().contains(field), "{name}: {}", e.message());
            // In a session the bad frame is answered in the stream, and the next frame is served.
            let mut out = g.session(tokio_stream::iter(vec![observation(0), obs, observation(2)])).await.unwrap().into_inner();
            assert!(out.message().await.unwrap().is_some_and(|c| c.error.is_none()), "{name}");
            let e = out.message().await.unwrap().and_then(|c| c.error).unwrap_or_else(|| panic!("{name}: no frame error"));
            assert_eq!((e.code.as_str(), e.field.as_str()), (rest_code(code), field), "{name} in a session");
            assert!(out.message().await.unwrap().is_some_and(|c| c.error.is_none() && c.timestep == 2), "{name}: the session goes on");
            let after = g.predict(predict(observation(0))).await.unwrap().into_inner().chunk.unwrap().actions;
            let bits = |a: &[f64]| a.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&after), bits(&before), "after {name}");
        }
        let e = g.predict(pb::PredictRequest { observation: None }).await.unwrap_err();
        assert_eq!((e.code(), grpc_field(&e)), (tonic::Code::InvalidArgument, Some("observation")));
        let e = g.get_model_info(pb::GetModelInfoRequest { name: "nope".into() }).await.unwrap_err();
        assert_eq!((e.code(), grpc_field(&e)), (tonic::Code::NotFound, Some("model")));
    })
    .await
}

/// POSTs `n` chunks of `size` spaces with chunked encoding (no content-length); returns the
/// status line.
fn chunked_post(addr: &str, n: usize, size: usize) -> String {
    use std::io::{BufRead, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(20))).unwrap();
    let _ = write!(s, "POST /v1/predict HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ntransfer-encoding: chunked\r\n\r\n");
    for _ in 0..n {
        // The server may answer and close before the whole body is sent.
        if write!(s, "{size:x}\r\n{}\r\n", " ".repeat(size)).is_err() {
            break;
        }
    }
    let _ = write!(s, "0\r\n\r\n");
    let mut line = String::new();
    let _ = std::io::BufReader::new(s).read_line(&mut line);
    line
}

#[tokio::test]
async fn payloads_over_the_limit_are_refused_on_both_apis() {
    bounded(async {
        let s = Server::demo_with("[limits]\nmax_request_bytes = 262144").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let mut big = predict_body();
        big["instruction"] = json!("x".repeat(300_000));
        let (status, v) = post(&c, &url, &big).await;
        assert_eq!((status, v["error"]["code"].as_str()), (413, Some("payload_too_large")), "{v}");
        let (status, v) = post(&c, &format!("{}/act", s.rest), &act_obs()).await;
        assert_eq!(status, 413, "two raw 224x224 frames exceed 256 KiB: {v}");
        // A body that lies about its length (chunked, no content-length) is cut at the limit.
        let addr = s.rest.trim_start_matches("http://").to_string();
        let head = tokio::task::spawn_blocking(move || chunked_post(&addr, 80, 4096)).await.unwrap();
        assert!(head.starts_with("HTTP/1.1 413"), "{head}");
        let mut g = grpc_client(&s).await;
        let e = g.predict(pb::PredictRequest { observation: Some(obs_with(|o| o.instruction = "x".repeat(300_000))) }).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        // Both still serve within the limit (PNG frames are small).
        assert_eq!(post(&c, &url, &predict_body()).await.0, 200);
        assert!(g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.is_ok());
    })
    .await
}

#[tokio::test]
async fn a_wrong_or_missing_token_is_refused_on_both_apis() {
    bounded(async {
        let s = Server::demo_with("[server]\nauth_token = \"s3cret\"").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        for (name, token) in [("missing", None), ("wrong", Some("Bearer nope")), ("not bearer", Some("Basic s3cret")), ("prefix", Some("Bearer s3cre"))] {
            let mut r = c.post(&url).json(&predict_body());
            if let Some(t) = token {
                r = r.header("authorization", t);
            }
            let r = r.send().await.unwrap();
            assert_eq!(r.status(), 401, "{name}");
            let v: Value = r.json().await.unwrap();
            assert_eq!(v["error"]["code"], "unauthenticated", "{name}: {v}");
            let r = c.post(format!("{}/act", s.rest)).json(&act_obs());
            let r = match token {
                Some(t) => r.header("authorization", t),
                None => r,
            };
            assert_eq!(r.send().await.unwrap().status(), 401, "/act {name}");
            let mut g = grpc_client(&s).await;
            let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
            if let Some(t) = token {
                req.metadata_mut().insert("authorization", t.parse().unwrap());
            }
            assert_eq!(g.predict(req).await.unwrap_err().code(), tonic::Code::Unauthenticated, "gRPC {name}");
            let mut req = tonic::Request::new(pb::ListModelsRequest {});
            if let Some(t) = token {
                req.metadata_mut().insert("authorization", t.parse().unwrap());
            }
            assert_eq!(g.list_models(req).await.unwrap_err().code(), tonic::Code::Unauthenticated, "gRPC ListModels {name}");
        }
        let r = c.post(&url).bearer_auth("s3cret").json(&predict_body()).send().await.unwrap();
        assert_eq!(r.status(), 200);
        let mut g = grpc_client(&s).await;
        let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(0)) });
        req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(g.predict(req).await.is_ok());
    })
    .await
}

/// Sends arbitrary bytes as a gRPC message (no protobuf encoding on the client side).
#[derive(Clone, Copy, Default)]
struct RawCodec;
struct RawBytes;

impl tonic::codec::Encoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        prost::bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawBytes {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        let mut v = vec![0; prost::bytes::Buf::remaining(src)];
        prost::bytes::Buf::copy_to_slice(src, &mut v);
        Ok(Some(v))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawBytes;
    type Decoder = RawBytes;
    fn encoder(&mut self) -> RawBytes {
        RawBytes
    }
    fn decoder(&mut self) -> RawBytes {
        RawBytes
    }
}

#[tokio::test]
async fn malformed_protobuf_is_invalid_argument_and_the_server_keeps_serving() {
    bounded(async {
        let s = Server::demo().ready().await;
        let channel = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.unwrap();
        let mut raw = tonic::client::Grpc::new(channel);
        for (name, bytes) in
            [("invalid wire type", vec![0x0f, 0xff, 0xff]), ("truncated field", vec![0x0a, 0x80]), ("length past the end", vec![0x0a, 0x7f, 0x01])]
        {
            raw.ready().await.unwrap();
            let path = tonic::codegen::http::uri::PathAndQuery::from_static("/vla.v1.PolicyService/Predict");
            let e = raw.unary(tonic::Request::new(bytes), path, RawCodec).await.unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{name}: {e:?}");
            assert!(e.message().contains("decode"), "{name}: {}", e.message());
        }
        let mut g = grpc_client(&s).await;
        assert!(g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.is_ok());
    })
    .await
}

/// The three JPEG corruptions: cut at half with `FF D9` appended, the middle 30 %
/// removed, the last 40 % zeroed with the end marker kept.
fn corrupt_jpegs(j: &[u8]) -> Vec<(&'static str, Vec<u8>)> {
    let n = j.len();
    let mut zeroed = j.to_vec();
    zeroed[n * 60 / 100..n - 2].fill(0);
    vec![
        ("JPEG cut at 50 % with FF D9 appended", [&j[..n / 2], &[0xFF, 0xD9][..]].concat()),
        ("JPEG with its middle 30 % removed", [&j[..n * 35 / 100], &j[n * 65 / 100..]].concat()),
        ("JPEG with its last 40 % zeroed, end marker kept", zeroed),
    ]
}

/// (offset, type, length) of each PNG chunk.
fn png_chunks(p: &[u8]) -> Vec<(usize, [u8; 4], usize)> {
    let mut out = Vec::new();
    let mut i = 8;
    while i + 8 <= p.len() {
        let len = u32::from_be_bytes(p[i..i + 4].try_into().unwrap()) as usize;
        out.push((i, p[i + 4..i + 8].try_into().unwrap(), len));
        i += 12 + len;
    }
    out
}

/// The PNG counterparts: IDAT bytes flipped (with and without a matching CRC), and IEND or
/// IDAT missing.
fn corrupt_pngs(p: &[u8]) -> Vec<(&'static str, Vec<u8>)> {
    let chunks = png_chunks(p);
    let (idat, _, len) = *chunks.iter().find(|c| &c.1 == b"IDAT").unwrap();
    let (iend, _, _) = *chunks.iter().find(|c| &c.1 == b"IEND").unwrap();
    let mut flipped = p.to_vec();
    flipped[idat + 8 + len / 2..idat + 8 + len / 2 + 16].iter_mut().for_each(|b| *b ^= 0x55);
    let mut recrc = flipped.clone();
    let crc = vla_testkit::crc32(&recrc[idat + 4..idat + 8 + len]);
    recrc[idat + 8 + len..idat + 12 + len].copy_from_slice(&crc.to_be_bytes());
    vec![
        ("PNG with a corrupt IDAT", flipped),
        ("PNG with a corrupt IDAT and a matching CRC", recrc),
        ("PNG without IEND", p[..iend].to_vec()),
        ("PNG without IDAT", [&p[..idat], &p[iend..]].concat()),
    ]
}

/// #24 item 5: every corruption gets a 400 naming the image (before, the JPEG ones got 200
/// with different actions), and the intact images still decode to the same answer.
#[tokio::test]
async fn corrupt_jpegs_and_pngs_get_a_400_naming_the_image() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        let full_jpeg = jpeg(224, 224);
        let body = |jpeg: &[u8], png: &[u8]| with(|b| b["images"] = json!([{"jpeg": b64(jpeg)}, {"png": b64(png)}]));
        let (status, intact) = send(&c, &url, &body(&full_jpeg, &png(224, 224, 2))).await;
        assert_eq!(status, 200, "{intact}");
        let mut n = 0;
        for (name, broken) in corrupt_jpegs(&full_jpeg) {
            let (status, v) = send(&c, &url, &body(&broken, &png(224, 224, 2))).await;
            check(name, status, &v, &bad("images[0]"));
            assert!(v["error"]["message"].as_str().unwrap_or("").contains("corrupt JPEG"), "{name}: {v}");
            n += 1;
        }
        for (name, broken) in corrupt_pngs(&png(224, 224, 2)) {
            let (status, v) = send(&c, &url, &body(&full_jpeg, &broken)).await;
            check(name, status, &v, &bad("images[1]"));
            n += 1;
        }
        assert_eq!(n, 7);
        let mut g = grpc_client(&s).await;
        for (name, broken) in corrupt_jpegs(&full_jpeg) {
            let e = g.predict(pb::PredictRequest { observation: Some(obs_with(|o| o.images[1] = encoded(pb::ImageFormat::Jpeg, broken))) }).await.unwrap_err();
            assert_eq!((e.code(), grpc_field(&e)), (tonic::Code::InvalidArgument, Some("images[1]")), "gRPC {name}: {e:?}");
        }
        let (status, again) = send(&c, &url, &body(&full_jpeg, &png(224, 224, 2))).await;
        assert_eq!((status, action_bits(&again)), (200, action_bits(&intact)));
    })
    .await
}

/// An RGBA PNG: a pattern, or (`flat`) all zeros, which compresses ~250:1.
fn rgba_png(w: u32, h: u32, flat: bool) -> Vec<u8> {
    let pixel = |x: u32, y: u32| if flat { image::Rgba([0; 4]) } else { image::Rgba([(x * 3) as u8, (y * 5) as u8, (x ^ y) as u8, 255]) };
    let img = image::RgbaImage::from_fn(w, h, pixel);
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// `VmRSS` or `VmHWM` of a process, in kB.
fn proc_kb(pid: u32, key: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("no {key}"));
    line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).unwrap()
}

/// Samples the server's VmRSS every 5 ms while `f` runs; returns f's output and the peak, in kB.
async fn peak_rss<T>(pid: u32, f: impl std::future::Future<Output = T>) -> (T, u64) {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let sampler = std::thread::spawn(move || {
        let mut peak = 0;
        // At most 120 s of samples.
        for _ in 0..24_000 {
            peak = peak.max(proc_kb(pid, "VmRSS:"));
            if flag.load(std::sync::atomic::Ordering::Relaxed) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        peak
    });
    let out = f.await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    (out, sampler.join().unwrap())
}

/// Posts `body` 16 times at once; the statuses, bodies and latencies.
async fn burst(url: &str, body: &Value) -> Vec<(u16, Value, std::time::Duration)> {
    let c = reqwest::Client::new();
    let tasks: Vec<_> = (0..16)
        .map(|_| {
            let (c, url, body) = (c.clone(), url.to_string(), body.clone());
            tokio::spawn(async move {
                let t = std::time::Instant::now();
                let (status, v) = post(&c, &url, &body).await;
                (status, v, t.elapsed())
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.unwrap());
    }
    out
}

/// #24 item 4: an 85 KB PNG whose header says 4096x4096 RGBA gets a fast 400 naming the
/// image and the limit (before: accepted, 16 such requests took RSS to 2 GB); 16 concurrent
/// requests with two images of the largest allowed size are answered with peak RSS under
/// baseline + 512 MB; the limit is exact and holds for raw images too.
#[tokio::test]
async fn images_over_max_image_pixels_get_a_fast_400_and_decoding_stays_bounded() {
    bounded(async {
        let s = Server::demo().ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        assert_eq!(post(&c, &url, &predict_body()).await.0, 200);
        let baseline = proc_kb(s.pid(), "VmRSS:");

        let huge = rgba_png(4096, 4096, true);
        assert!(huge.len() < 1 << 20, "a small body: {} bytes", huge.len());
        let body = |png: &[u8]| with(|b| b["images"] = json!([{"png": b64(png)}, {"png": b64(png)}]));
        let Req::Json(huge_body) = body(&huge) else { unreachable!() };
        let (answers, huge_peak) = peak_rss(s.pid(), burst(&url, &huge_body)).await;
        for (status, v, t) in &answers {
            check("4096x4096 RGBA PNG", *status, v, &bad("images[0]"));
            assert!(v["error"]["message"].as_str().unwrap_or("").contains("max_image_pixels"), "{v}");
            assert!(*t < std::time::Duration::from_secs(2), "a refusal took {t:?}");
        }
        let huge_ms = answers.iter().map(|a| a.2.as_millis()).max().unwrap_or(0);

        // The largest allowed (1280x1024 RGBA, the default max_image_pixels), then one row more.
        let Req::Json(max_body) = body(&rgba_png(1280, 1024, false)) else { unreachable!() };
        let (answers, peak) = peak_rss(s.pid(), burst(&url, &max_body)).await;
        assert!(answers.iter().all(|a| a.0 == 200), "{:?}", answers.iter().map(|a| (a.0, a.1.to_string())).collect::<Vec<_>>());
        let max_ms = answers.iter().map(|a| a.2.as_millis()).max().unwrap_or(0);
        let hwm = proc_kb(s.pid(), "VmHWM:");
        eprintln!(
            "RSS baseline {} MB; peak during 16x2 4096x4096 refusals {} MB (slowest {huge_ms} ms); during 16x2 1280x1024 RGBA {} MB (slowest {max_ms} ms); VmHWM {} MB",
            baseline / 1024,
            huge_peak / 1024,
            peak / 1024,
            hwm / 1024
        );
        assert!(peak < baseline + 512 * 1024, "peak RSS {peak} kB over baseline {baseline} kB + 512 MB");
        let (status, v) = send(&c, &url, &body(&rgba_png(1280, 1025, true))).await;
        check("1280x1025 PNG", status, &v, &bad("images[0]"));
        let raw = vec![0u8; 1145 * 1145 * 3];
        let (status, v) = send(&c, &url, &with(|b| b["images"][0] = json!({"raw": b64(&raw), "height": 1145, "width": 1145, "channels": 3}))).await;
        check("raw 1145x1145", status, &v, &bad("images[0].height"));
        assert!(v["error"]["message"].as_str().unwrap_or("").contains("max_image_pixels"), "{v}");
    })
    .await
}

/// `max_image_pixels` and `max_concurrent_decodes` come from `[limits]`; 0 is refused at start.
#[tokio::test]
async fn the_image_limits_are_configurable() {
    bounded(async {
        let s = Server::demo_with("[limits]\nmax_image_pixels = 50176\nmax_concurrent_decodes = 1").ready().await;
        let c = reqwest::Client::new();
        let url = format!("{}/v1/predict", s.rest);
        assert_eq!(post(&c, &url, &predict_body()).await.0, 200, "224x224 = 50176 fits");
        let (status, v) = send(&c, &url, &with(|b| b["images"][1] = json!({"png": b64(&png(225, 224, 2))}))).await;
        check("225x224 over a 50176-pixel limit", status, &v, &bad("images[1]"));
        let answers = burst(&url, &predict_body()).await;
        assert!(answers.iter().all(|a| a.0 == 200), "one decode at a time still serves a burst");
        let toml = format!("[limits]\nmax_concurrent_decodes = 0\n{DEMO_MODEL}");
        let f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
        std::fs::write(f.path(), toml).unwrap();
        let out = std::process::Command::new(BIN).args(["serve", "--check", "--config"]).arg(f.path()).output().unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("max_concurrent_decodes"), "{}", String::from_utf8_lossy(&out.stderr));
    })
    .await
}
