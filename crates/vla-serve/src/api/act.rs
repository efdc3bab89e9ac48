//! `POST /act`, compatible with OpenVLA-OFT's `deploy.py`: a json-numpy observation
//! (`full_image`, keys containing `wrist` in key order, `state`, `instruction`), optionally
//! wrapped as `{"encoded": "<json string>"}`; the answer is a list of `horizon` json-numpy
//! `<f8` arrays of shape `[action_dim]` (a JSON string when the request was wrapped).
//! Unlike upstream, failures are 4xx/5xx with a JSON error body, never HTTP 200 `"error"`.

use std::collections::HashMap;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::Json;
use base64::Engine as _;
use serde_json::{json, Map, Value};

use crate::api::body::{base64_field, client_deadline, read_body};
use crate::engine::service::App;
use crate::error::{ServeError, ServeResult};
use crate::request::{ImageInput, RequestInput};

/// A decoded json-numpy array.
#[derive(Debug, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

fn item_size(dtype: &str) -> Option<usize> {
    match dtype {
        "|u1" | "<u1" => Some(1),
        "<f4" => Some(4),
        "<f8" => Some(8),
        _ => None,
    }
}

/// `{"__numpy__": "<base64>", "dtype": "<descr>", "shape": [...]}` → bytes, checked.
pub fn numpy(v: &Value, field: &str) -> ServeResult<NdArray> {
    let obj = v.as_object().ok_or_else(|| ServeError::invalid(field, "expected a json-numpy object"))?;
    let b64 = obj.get("__numpy__").and_then(Value::as_str).ok_or_else(|| ServeError::invalid(field, "missing `__numpy__` (base64 string)"))?;
    let dtype = obj.get("dtype").and_then(Value::as_str).ok_or_else(|| ServeError::invalid(format!("{field}.dtype"), "required"))?;
    let size = item_size(dtype).ok_or_else(|| ServeError::invalid(format!("{field}.dtype"), format!("`{dtype}` is not one of |u1, <f4, <f8")))?;
    let shape = obj
        .get("shape")
        .and_then(Value::as_array)
        .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<Vec<_>>>())
        .ok_or_else(|| ServeError::invalid(format!("{field}.shape"), "expected a list of non-negative integers"))?;
    let data = base64_field(b64, &format!("{field}.__numpy__"))?;
    let want = shape.iter().try_fold(size, |acc, d| acc.checked_mul(*d));
    if want != Some(data.len()) {
        return Err(ServeError::invalid(field, format!("{} bytes do not match shape {shape:?} of {dtype}", data.len())));
    }
    Ok(NdArray { dtype: dtype.into(), shape, data })
}

/// An `[H, W, 3]` uint8 array as a raw image.
fn image(v: &Value, field: &str) -> ServeResult<ImageInput> {
    let a = numpy(v, field)?;
    if a.dtype != "|u1" && a.dtype != "<u1" {
        return Err(ServeError::invalid(format!("{field}.dtype"), format!("images must be uint8 (|u1), got `{}`", a.dtype)));
    }
    match a.shape[..] {
        [height, width, channels @ (1 | 3)] => Ok(ImageInput::Raw { data: a.data, height, width, channels }),
        [height, width] => Ok(ImageInput::Raw { data: a.data, height, width, channels: 1 }),
        _ => Err(ServeError::invalid(format!("{field}.shape"), format!("expected [H, W, 3], got {:?}", a.shape))),
    }
}

/// `state` as a json-numpy float array or a plain list of numbers.
fn state(v: &Value) -> ServeResult<Vec<f32>> {
    if let Some(list) = v.as_array() {
        return list.iter().map(|x| x.as_f64().map(|x| x as f32)).collect::<Option<Vec<_>>>().ok_or_else(|| ServeError::invalid("state", "expected numbers"));
    }
    let a = numpy(v, "state")?;
    // One state vector: `[D]`, or `[1, D]` (a batch of one); never a silently flattened matrix.
    if !matches!(a.shape[..], [_] | [1, _]) {
        return Err(ServeError::invalid("state.shape", format!("expected one state vector [D] (or [1, D]), got {:?}", a.shape)));
    }
    match a.dtype.as_str() {
        "<f4" => Ok(a.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()),
        "<f8" => Ok(a.data.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32).collect()),
        other => Err(ServeError::invalid("state.dtype", format!("must be <f4 or <f8, got `{other}`"))),
    }
}

/// The observation object as the shared request input.
pub fn act_input(obs: &Map<String, Value>) -> ServeResult<RequestInput> {
    let full = obs.get("full_image").ok_or_else(|| ServeError::invalid("full_image", "required"))?;
    let mut images = vec![image(full, "full_image")?];
    for (k, v) in obs.iter().filter(|(k, _)| k.contains("wrist")) {
        images.push(image(v, k)?);
    }
    let instruction = match obs.get("instruction") {
        Some(Value::String(s)) => s.clone(),
        Some(_) => return Err(ServeError::invalid("instruction", "expected a string")),
        None => return Err(ServeError::invalid("instruction", "required")),
    };
    let proprio = obs.get("state").map(state).transpose()?.unwrap_or_default();
    Ok(RequestInput { instruction, images, proprio, ..Default::default() })
}

/// An error from the shared decoder, its field named as the `/act` payload names it
/// (`images[1].height` → `wrist_image.height`, `proprio[2]` → `state[2]`).
fn act_error(mut e: ServeError, obs: &Map<String, Value>) -> ServeError {
    let keys: Vec<&str> = std::iter::once("full_image").chain(obs.keys().map(String::as_str).filter(|k| k.contains("wrist"))).collect();
    let renamed = e.field.as_deref().and_then(|f| {
        if let Some(rest) = f.strip_prefix("proprio") {
            return Some(format!("state{rest}"));
        }
        let (i, rest) = f.strip_prefix("images[")?.split_once(']')?;
        Some(format!("{}{rest}", keys.get(i.parse::<usize>().ok()?)?))
    });
    if renamed.is_some() {
        e.field = renamed;
    }
    e
}

/// Unwraps `{"encoded": "<json>"}`; returns the observation and whether it was wrapped.
fn observation(payload: Value) -> ServeResult<(Map<String, Value>, bool)> {
    let Value::Object(map) = payload else { return Err(ServeError::invalid("body", "expected a JSON object")) };
    let Some(encoded) = map.get("encoded") else { return Ok((map, false)) };
    if map.len() != 1 {
        return Err(ServeError::invalid("encoded", "an encoded payload takes no other keys"));
    }
    let text = encoded.as_str().ok_or_else(|| ServeError::invalid("encoded", "expected a JSON string"))?;
    match serde_json::from_str(text) {
        Ok(Value::Object(inner)) => Ok((inner, true)),
        Ok(_) => Err(ServeError::invalid("encoded", "expected an encoded JSON object")),
        Err(e) => Err(ServeError::invalid("encoded", format!("invalid JSON: {e}"))),
    }
}

fn numpy_f8(row: &[f64]) -> Value {
    let bytes: Vec<u8> = row.iter().flat_map(|v| v.to_le_bytes()).collect();
    json!({"__numpy__": base64::engine::general_purpose::STANDARD.encode(bytes), "dtype": "<f8", "shape": [row.len()]})
}

pub async fn act(State(app): State<Arc<App>>, Query(q): Query<HashMap<String, String>>, headers: HeaderMap, body: Body) -> Result<Json<Value>, ServeError> {
    let bytes = read_body(&app, &headers, body).await?;
    let payload: Value = serde_json::from_slice(&bytes).map_err(|e| ServeError::invalid("body", format!("invalid JSON: {e}")))?;
    let (obs, wrapped) = observation(payload)?;
    let input = act_input(&obs)?;
    let answer = app.predict(q.get("model").map(String::as_str), input, client_deadline(&headers)?, "act").await.map_err(|e| act_error(e, &obs))?;
    let chunk = Value::Array(answer.prediction.actions.iter().map(|r| numpy_f8(r)).collect());
    Ok(Json(if wrapped { Value::String(chunk.to_string()) } else { chunk }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr(dtype: &str, shape: &[usize], data: &[u8]) -> Value {
        json!({"__numpy__": base64::engine::general_purpose::STANDARD.encode(data), "dtype": dtype, "shape": shape})
    }

    #[test]
    fn wrist_keys_follow_full_image_in_key_order() -> ServeResult<()> {
        let img = arr("|u1", &[1, 2, 3], &[0; 6]);
        let mut obs = Map::new();
        obs.insert("instruction".into(), json!("go"));
        obs.insert("wrist_image_right".into(), arr("|u1", &[2, 1, 3], &[1; 6]));
        obs.insert("full_image".into(), img);
        obs.insert("wrist_image_left".into(), arr("|u1", &[1, 1, 3], &[2; 3]));
        obs.insert("state".into(), arr("<f8", &[2], &[0u8; 16]));
        let input = act_input(&obs)?;
        let heights: Vec<usize> = input.images.iter().map(|i| if let ImageInput::Raw { height, .. } = i { *height } else { 0 }).collect();
        assert_eq!(heights, vec![1, 2, 1]);
        assert_eq!(input.proprio, vec![0.0, 0.0]);
        Ok(())
    }

    #[test]
    fn bad_arrays_name_their_key() {
        let bad_len = arr("|u1", &[2, 2, 3], &[0; 5]);
        assert_eq!(numpy(&bad_len, "full_image").err().and_then(|e| e.field), Some("full_image".into()));
        let bad_dtype = arr("<i2", &[1], &[0; 2]);
        assert_eq!(numpy(&bad_dtype, "state").err().and_then(|e| e.field), Some("state.dtype".into()));
    }

    #[test]
    fn a_state_matrix_is_refused_not_flattened() {
        let f4 = |shape: &[usize], n: usize| arr("<f4", shape, &vec![0u8; 4 * n]);
        assert_eq!(state(&f4(&[2, 4], 8)).err().and_then(|e| e.field), Some("state.shape".into()));
        assert_eq!(state(&f4(&[1, 8], 8)).map(|v| v.len()).ok(), Some(8));
        assert_eq!(state(&f4(&[8], 8)).map(|v| v.len()).ok(), Some(8));
    }

    #[test]
    fn the_envelope_is_unwrapped() -> ServeResult<()> {
        let (obs, wrapped) = observation(json!({"encoded": "{\"instruction\": \"go\"}"}))?;
        assert!(wrapped && obs.contains_key("instruction"));
        Ok(())
    }

    #[test]
    fn actions_encode_as_little_endian_f8() {
        let v = numpy_f8(&[1.5, -2.0]);
        let a = numpy(&v, "x").ok();
        let back: Option<Vec<f64>> = a.map(|a| a.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect());
        assert_eq!(back, Some(vec![1.5, -2.0]));
    }
}
