//! openpi-compatible websocket endpoint, so an unchanged `openpi_client` drives vla-serve:
//! on connect one msgpack frame of metadata, then strict request/response of msgpack maps
//! whose numpy arrays travel as `{"__ndarray__": true, "data", "dtype", "shape"}`; `GET
//! /healthz` answers "OK" on the same port. Only numeric dtypes are accepted (no pickle,
//! no object arrays). A bad observation is answered with a text frame (the openpi client
//! raises it as an error) naming the openpi key at fault (`prompt`, `observation/state`,
//! `observation/image`), and the connection stays open; an internal failure also closes it
//! with 1011, as openpi does, and a frame over `max_request_bytes` with 1009.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use rmpv::Value;
use tokio::sync::watch;

use crate::engine::service::{Answer, App};
use crate::engine::timeline::Timeline;
use crate::error::{Code, ServeError, ServeResult};
use crate::request::chunking::TimelineInput;
use crate::request::{ImageInput, RequestInput};

/// The endpoint's state: the app and the model it answers for.
#[derive(Clone)]
struct Ws {
    app: Arc<App>,
    model: Option<String>,
    stop: watch::Receiver<bool>,
}

pub fn router(app: Arc<App>, model: Option<String>, stop: watch::Receiver<bool>) -> Router {
    Router::new().route("/healthz", get(|| async { "OK\n" })).fallback(get(upgrade)).with_state(Ws { app, model, stop })
}

async fn upgrade(State(ws): State<Ws>, headers: HeaderMap, up: WebSocketUpgrade) -> Response {
    // openpi clients send `Authorization: Api-Key <key>`; a bearer token works too.
    let header = headers.get("authorization").and_then(|v| v.to_str().ok()).map(|h| match h.strip_prefix("Api-Key ") {
        Some(key) => format!("Bearer {key}"),
        None => h.to_string(),
    });
    if let Err(e) = ws.app.authorize(header.as_deref()) {
        return e.into_response();
    }
    let limit = ws.app.limits.max_request_bytes;
    up.max_message_size(limit).max_frame_size(limit).on_upgrade(move |socket| session(ws, socket))
}

/// One client connection: metadata, then one answer per observation until it hangs up.
async fn session(mut ws: Ws, mut socket: WebSocket) {
    if socket.send(Message::Binary(pack(&metadata(&ws)).into())).await.is_err() {
        return;
    }
    let mut prev_total_ms: Option<f64> = None;
    // The connection's action timeline: its last chunk, for joining the next.
    let mut timeline = Timeline::default();
    loop {
        let msg = tokio::select! {
            m = socket.recv() => m,
            _ = ws.stop.wait_for(|s| *s) => break,
        };
        let start = Instant::now();
        let reply = match msg {
            Some(Ok(Message::Binary(bytes))) => infer(&ws, &bytes, prev_total_ms, &mut timeline).await,
            Some(Ok(Message::Text(_))) => Err(ServeError::invalid("body", "expected a binary msgpack frame")),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Err(e)) => return refuse_frame(&mut socket, &e, ws.app.limits.max_request_bytes).await,
            Some(Ok(Message::Close(_))) | None => return,
        };
        let sent = match reply {
            Ok(frame) => socket.send(Message::Binary(frame.into())).await,
            Err(e) => send_error(&mut socket, &e).await,
        };
        if sent.is_err() {
            return;
        }
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
    let bye = CloseFrame { code: axum::extract::ws::close_code::AWAY, reason: "server shutting down".into() };
    let _ = socket.send(Message::Close(Some(bye))).await;
}

/// A frame the socket could not read: over the size limit it is closed with 1009 and the
/// reason (the client's frame is not read further); otherwise the connection just ends.
async fn refuse_frame(socket: &mut WebSocket, e: &axum::Error, limit: usize) {
    if !is_too_large(e) {
        tracing::debug!(error = %e, "openpi: websocket read failed");
        return;
    }
    let reason = format!("message too large: the limit is {limit} bytes (max_request_bytes)");
    let close = CloseFrame { code: axum::extract::ws::close_code::SIZE, reason: reason.into() };
    let _ = socket.send(Message::Close(Some(close))).await;
}

/// tungstenite's `Capacity` error (frame or message over the limit), found by its text:
/// axum does not re-export the type.
fn is_too_large(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if err.to_string().starts_with("Space limit exceeded") {
            return true;
        }
        cur = err.source();
    }
    false
}

/// The error as JSON text (the client raises it); internal errors also close with 1011.
async fn send_error(socket: &mut WebSocket, e: &ServeError) -> Result<(), axum::Error> {
    socket.send(Message::Text(e.json_body().to_string().into())).await?;
    if e.code == Code::Internal {
        let close = CloseFrame { code: axum::extract::ws::close_code::ERROR, reason: "internal server error; details in the previous frame".into() };
        socket.send(Message::Close(Some(close))).await?;
        return Err(axum::Error::new("closed after an internal error"));
    }
    Ok(())
}

fn metadata(ws: &Ws) -> Value {
    let Ok(handle) = ws.app.engine.get(ws.model.as_deref()) else { return Value::Map(vec![]) };
    let mut m = vec![(key("model"), Value::from(handle.name.as_str()))];
    if let Ok(info) = handle.info() {
        m.push((key("family"), Value::from(info.family.as_str())));
        m.push((key("action_horizon"), Value::from(info.horizon as u64)));
        m.push((key("action_dim"), Value::from(info.action_dim as u64)));
        m.push((key("cameras"), Value::Array(info.cameras.iter().map(|c| Value::from(c.as_str())).collect())));
    }
    Value::Map(m)
}

async fn infer(ws: &Ws, bytes: &[u8], prev_total_ms: Option<f64>, timeline: &mut Timeline) -> ServeResult<Vec<u8>> {
    let mut rest = bytes;
    let obs = rmpv::decode::read_value(&mut rest).map_err(|e| ServeError::invalid("body", format!("not msgpack: {e}")))?;
    if !rest.is_empty() {
        return Err(ServeError::invalid("body", format!("{} trailing bytes after the msgpack observation", rest.len())));
    }
    let (input, keys) = observation(&obs)?;
    let t = Instant::now();
    let answer = ws.app.predict_stream(ws.model.as_deref(), input, None, "openpi", timeline).await.map_err(|e| keys.rename(e))?;
    Ok(pack(&response(&answer, t.elapsed().as_secs_f64() * 1e3, prev_total_ms)))
}

fn response(a: &Answer, server_ms: f64, prev_total_ms: Option<f64>) -> Value {
    let rows = a.prediction.actions.len();
    let flat: Vec<f64> = a.prediction.actions.iter().flatten().copied().collect();
    let mut server = vec![(key("infer_ms"), Value::F64(server_ms))];
    if let Some(p) = prev_total_ms {
        server.push((key("prev_total_ms"), Value::F64(p)));
    }
    Value::Map(vec![
        (key("actions"), ndarray_f64(&flat, &[rows, a.info.action_dim])),
        (key("policy_timing"), Value::Map(vec![(key("infer_ms"), Value::F64(a.timing.model_ms))])),
        (key("server_timing"), Value::Map(server)),
        (key("uncertainty"), msgpack(&a.certainty.json())),
        (key("needs_attention"), Value::Boolean(a.certainty.needs_attention)),
        (key("timeline"), msgpack(&a.placement.json())),
    ])
}

/// A JSON value as msgpack (string keys), for the answers REST also gives.
fn msgpack(v: &serde_json::Value) -> Value {
    use serde_json::Value as J;
    match v {
        J::Null => Value::Nil,
        J::Bool(b) => Value::Boolean(*b),
        J::Number(n) => n.as_u64().map(Value::from).or_else(|| n.as_i64().map(Value::from)).unwrap_or_else(|| Value::F64(n.as_f64().unwrap_or(f64::NAN))),
        J::String(s) => Value::from(s.as_str()),
        J::Array(a) => Value::Array(a.iter().map(msgpack).collect()),
        J::Object(o) => Value::Map(o.iter().map(|(k, v)| (key(k), msgpack(v))).collect()),
    }
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

fn key(s: &str) -> Value {
    Value::from(s)
}

/// `np.ndarray` as openpi's msgpack_numpy packs it (byte-string keys).
fn ndarray_f64(data: &[f64], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&n| Value::from(n as u64)).collect())),
    ])
}

/// Camera keys of the openpi example clients, in the model's camera order.
const CAMERA_KEYS: [&[&str]; 3] = [
    &["observation/image", "observation/exterior_image_1_left", "image/base_0_rgb"],
    &["observation/wrist_image", "observation/wrist_image_left", "image/left_wrist_0_rgb"],
    &["observation/right_wrist_image", "image/right_wrist_0_rgb"],
];

/// The openpi keys one observation used, to name them in errors found past this module.
struct Keys {
    cameras: Vec<&'static str>,
    state: &'static str,
}

impl Keys {
    /// The shared decoder's field (`instruction`, `images[1].height`, `proprio[3]`) as the
    /// openpi key the client sent (`prompt`, `observation/wrist_image`, `observation/state[3]`).
    fn rename(&self, mut e: ServeError) -> ServeError {
        let Some(field) = e.field.take() else { return e };
        e.field = Some(self.key(&field));
        e
    }

    fn key(&self, field: &str) -> String {
        let missing = || CAMERA_KEYS.get(self.cameras.len()).map_or(CAMERA_KEYS[0][0], |k| k[0]);
        let camera = |i: usize| self.cameras.get(i).copied().unwrap_or_else(missing);
        if field == "instruction" {
            return "prompt".into();
        }
        if field == "images" {
            return missing().into();
        }
        if let Some(rest) = field.strip_prefix("images[") {
            return rest.split(']').next().and_then(|i| i.parse().ok()).map_or_else(|| missing().to_string(), |i| camera(i).to_string());
        }
        match field.strip_prefix("proprio") {
            Some(index) => format!("{}{index}", self.state),
            None => field.to_string(),
        }
    }
}

/// An openpi observation (LIBERO or DROID keys, or the model's own camera names under
/// `image`) as the shared request input, and the keys it used.
fn observation(obs: &Value) -> ServeResult<(RequestInput, Keys)> {
    let map = obs.as_map().ok_or_else(|| ServeError::invalid("body", "the observation must be a msgpack map"))?;
    let (mut images, mut cameras) = (Vec::new(), Vec::new());
    for keys in CAMERA_KEYS {
        match keys.iter().find_map(|k| lookup(map, k).map(|v| (*k, v))) {
            Some((k, v)) => {
                images.push(image(v, k)?);
                cameras.push(k);
            }
            None => break,
        }
    }
    let prompt = lookup(map, "prompt").ok_or_else(|| ServeError::invalid("prompt", "required"))?;
    let instruction = prompt.as_str().ok_or_else(|| ServeError::invalid("prompt", "must be a string"))?.to_string();
    // vla-serve's additions, for reproducible chunks: `seed` (int) and `noise` (the initial
    // noise array, like openpi's own `Policy.infer(noise=...)`).
    let seed = match lookup(map, "seed") {
        Some(v) => Some(v.as_u64().ok_or_else(|| ServeError::invalid("seed", "must be a non-negative integer"))?),
        None => None,
    };
    let noise = lookup(map, "noise").map(|v| floats(v, "noise")).transpose()?.unwrap_or_default();
    let (proprio, state) = state(map)?;
    let timeline = timeline_keys(map)?;
    Ok((RequestInput { instruction, images, proprio, seed, noise, timeline, ..Default::default() }, Keys { cameras, state }))
}

/// vla-serve's timeline keys: `timestep` (the control step the observation was captured
/// at), `delay_steps` or `control_hz`. The connection remembers its last chunk.
fn timeline_keys(map: &[(Value, Value)]) -> ServeResult<TimelineInput> {
    let count = |k: &str| lookup(map, k).map(|v| v.as_u64().ok_or_else(|| ServeError::invalid(k, "must be a non-negative integer"))).transpose();
    let control_hz = lookup(map, "control_hz").map(|v| v.as_f64().ok_or_else(|| ServeError::invalid("control_hz", "must be a number"))).transpose()?;
    let delay_steps = count("delay_steps")?.map(|d| u32::try_from(d).unwrap_or(u32::MAX));
    Ok(TimelineInput { timestep: count("timestep")?, delay_steps, control_hz, ..Default::default() })
}

/// `observation/state`, or DROID's joint positions followed by the gripper position; and
/// the key to name in errors.
fn state(map: &[(Value, Value)]) -> ServeResult<(Vec<f32>, &'static str)> {
    if let Some(v) = lookup(map, "observation/state").or_else(|| lookup(map, "state")) {
        return Ok((floats(v, "observation/state")?, "observation/state"));
    }
    let key = "observation/joint_position";
    match (lookup(map, key), lookup(map, "observation/gripper_position")) {
        (Some(j), Some(g)) => Ok(([floats(j, key)?, floats(g, "observation/gripper_position")?].concat(), key)),
        _ => Ok((Vec::new(), "observation/state")),
    }
}

/// A key at the top level, or `a/b` as `map[a][b]` (nested dicts, e.g. `image/base_0_rgb`).
fn lookup<'a>(map: &'a [(Value, Value)], k: &str) -> Option<&'a Value> {
    let direct = map.iter().find(|(key, _)| key_is(key, k)).map(|(_, v)| v);
    direct.or_else(|| {
        let (head, rest) = k.split_once('/')?;
        let inner = map.iter().find(|(key, _)| key_is(key, head))?.1.as_map()?;
        lookup(inner, rest)
    })
}

fn key_is(key: &Value, k: &str) -> bool {
    match key {
        Value::String(s) => s.as_str() == Some(k),
        Value::Binary(b) => b == k.as_bytes(),
        _ => false,
    }
}

/// A decoded numpy array: its dtype string, shape and raw bytes.
struct NdArray<'a> {
    dtype: &'a str,
    shape: Vec<usize>,
    data: &'a [u8],
}

fn ndarray<'a>(v: &'a Value, field: &str) -> ServeResult<NdArray<'a>> {
    let bad = |m: &str| ServeError::invalid(field, m.to_string());
    let map = v.as_map().filter(|m| lookup(m, "__ndarray__").is_some()).ok_or_else(|| bad("expected a numpy array"))?;
    let dtype = lookup(map, "dtype").and_then(|d| d.as_str()).ok_or_else(|| bad("array without a dtype"))?;
    let shape = lookup(map, "shape").and_then(|s| s.as_array()).ok_or_else(|| bad("array without a shape"))?;
    let shape = shape.iter().map(|n| n.as_u64().map(|n| n as usize)).collect::<Option<Vec<_>>>().ok_or_else(|| bad("shape must be non-negative integers"))?;
    let data = match lookup(map, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => return Err(bad("array data must be bytes")),
    };
    let width =
        dtype_width(dtype).ok_or_else(|| ServeError::invalid(field, format!("dtype `{dtype}` is not accepted (numeric little-endian or byte dtypes only)")))?;
    let count = shape.iter().try_fold(1usize, |n, d| n.checked_mul(*d)).ok_or_else(|| bad("shape overflows"))?;
    if count.checked_mul(width) != Some(data.len()) {
        return Err(ServeError::invalid(field, format!("{} data bytes do not fill shape {shape:?} of {dtype}", data.len())));
    }
    Ok(NdArray { dtype, shape, data })
}

/// Bytes per element of the dtypes accepted; `None` for the rest (objects, void, complex,
/// half floats, big-endian).
fn dtype_width(dtype: &str) -> Option<usize> {
    match dtype {
        "|u1" | "|i1" | "|b1" => Some(1),
        "<f4" | "<i4" | "<u4" => Some(4),
        "<f8" | "<i8" | "<u8" => Some(8),
        "<i2" | "<u2" => Some(2),
        _ => None,
    }
}

/// Elements as f64 (integers and floats alike).
fn elements(a: &NdArray) -> Vec<f64> {
    let w = dtype_width(a.dtype).unwrap_or(1);
    a.data
        .chunks_exact(w)
        .map(|c| match a.dtype {
            "<f4" => f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64,
            "<f8" => f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]),
            "<i4" => i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64,
            "<u4" => u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64,
            "<i8" => i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f64,
            "<u8" => u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f64,
            "<i2" => i16::from_le_bytes([c[0], c[1]]) as f64,
            "<u2" => u16::from_le_bytes([c[0], c[1]]) as f64,
            "|i1" => c[0] as i8 as f64,
            _ => c[0] as f64,
        })
        .collect()
}

/// A state vector: a numeric array or a msgpack list of numbers.
fn floats(v: &Value, field: &str) -> ServeResult<Vec<f32>> {
    if let Some(list) = v.as_array() {
        return list.iter().map(|x| x.as_f64().map(|f| f as f32)).collect::<Option<Vec<_>>>().ok_or_else(|| ServeError::invalid(field, "must hold numbers"));
    }
    Ok(elements(&ndarray(v, field)?).into_iter().map(|x| x as f32).collect())
}

/// A float image in [0, 1] as bytes; NaN or ±Inf is refused rather than turned into a pixel.
fn float_pixels(a: &NdArray, field: &str) -> ServeResult<Vec<u8>> {
    let values = elements(a);
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(ServeError::invalid(field, format!("float image holds {} at element {i}; values must be finite, in [0, 1]", values[i]))),
        None => Ok(values.into_iter().map(|x| (255.0 * x).clamp(0.0, 255.0) as u8).collect()),
    }
}

/// An image as openpi's `_parse_image` takes it: uint8 or float in [0, 1], HWC or CHW.
fn image(v: &Value, field: &str) -> ServeResult<ImageInput> {
    let a = ndarray(v, field)?;
    let (h, w, chw) = match a.shape[..] {
        [h, w, 3] => (h, w, false),
        [3, h, w] => (h, w, true),
        _ => return Err(ServeError::invalid(field, format!("shape {:?} is not [H, W, 3] or [3, H, W]", a.shape))),
    };
    let values: Vec<u8> = match a.dtype {
        "|u1" => a.data.to_vec(),
        "<f4" | "<f8" => float_pixels(&a, field)?,
        other => return Err(ServeError::invalid(field, format!("image dtype `{other}` is not uint8 or float"))),
    };
    let data = if chw { (0..h * w).flat_map(|p| (0..3).map(move |c| (c, p))).map(|(c, p)| values[c * h * w + p]).collect() } else { values };
    Ok(ImageInput::Raw { data, height: h, width: w, channels: 3 })
}
