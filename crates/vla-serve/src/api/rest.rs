//! The REST front end (axum): `/v1/predict`, `/act`, models, health, readiness, metrics.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::{json, Value};

use crate::api::body::{base64_field, client_deadline, parse_json, read_body};
use crate::engine::service::{Answer, App};
use crate::engine::ModelState;
use crate::error::{Code, ServeError, ServeResult};
use crate::request::chunking::{CrossfadeOverrides, RtcOverrides, TimelineInput};
use crate::request::overrides::UaorOverrides;
use crate::request::{ImageFormat, ImageInput, RequestInput};

pub fn router(app: Arc<App>) -> Router {
    let guarded = Router::new()
        .route("/v1/predict", post(predict))
        .route("/act", post(crate::api::act::act))
        .route("/v1/models", get(list_models))
        .route("/v1/models/{name}", get(get_model))
        .route("/v1/dashboard", get(crate::api::dashboard::stats))
        .route_layer(middleware::from_fn_with_state(app.clone(), auth));
    Router::new()
        .route("/healthz", get(|| async { Json(json!({"status": "ok"})) }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .merge(crate::api::dashboard::pages())
        .merge(guarded)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(app)
}

/// A 405 with the same JSON error body as every other refusal.
async fn method_not_allowed(req: Request) -> ServeError {
    let what = format!("{} is not allowed on {}", req.method(), req.uri().path());
    let _ = axum::body::to_bytes(req.into_body(), 1 << 20).await;
    ServeError::new(Code::MethodNotAllowed, what)
}

/// A 404 that reads the request's body first (up to 1 MiB): a body left unread makes the
/// server close the connection, and a client that pooled it may fail its next request.
async fn not_found(req: Request) -> ServeError {
    let _ = axum::body::to_bytes(req.into_body(), 1 << 20).await;
    ServeError::new(Code::NotFound, "no such route")
}

async fn auth(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let header = req.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
    match app.authorize(header) {
        Ok(()) => next.run(req).await,
        Err(e) => {
            // Read and discard the body (bounded) so a client still writing it reads the 401
            // instead of a broken pipe (always so over TLS); then close the connection anyway.
            crate::api::transport::discard_body(req.into_body(), app.limits.max_request_bytes).await;
            let mut r = e.into_response();
            r.headers_mut().insert(header::CONNECTION, header::HeaderValue::from_static("close"));
            r
        }
    }
}

/// A `/v1/predict` body as the model it names and the shared request input (also the fuzz
/// target's entry point, `fuzz/fuzz_targets/decoders.rs`).
pub fn decode_predict_body(bytes: &[u8]) -> ServeResult<(Option<String>, RequestInput)> {
    parse_json::<PredictBody>(bytes)?.into_input()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageBody {
    png: Option<String>,
    jpeg: Option<String>,
    raw: Option<String>,
    height: Option<usize>,
    width: Option<usize>,
    channels: Option<usize>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PredictBody {
    model: Option<String>,
    instruction: String,
    images: Vec<ImageBody>,
    #[serde(default)]
    proprio: Vec<f32>,
    #[serde(default)]
    uaor: UaorOverrides,
    #[serde(default)]
    trace: bool,
    seed: Option<u64>,
    center_crop: Option<bool>,
    /// `[[..noise_dim] x horizon]` or flat, row-major.
    #[serde(default)]
    noise: Option<Noise>,
    steps: Option<u32>,
    guidance: Option<f32>,
    /// The action timeline (stateless form): the observation's control step, the delay in
    /// steps (or the control rate to estimate it), the not-yet-executed rest of the last
    /// chunk, and how to join it.
    timestep: Option<u64>,
    delay_steps: Option<u32>,
    control_hz: Option<f64>,
    prev_actions: Option<Vec<Vec<f64>>>,
    crossfade: Option<CrossfadeOverrides>,
    rtc: Option<RtcOverrides>,
}

/// Initial noise as nested rows or one flat row-major list.
#[derive(Deserialize)]
#[serde(untagged)]
enum Noise {
    Rows(Vec<Vec<f32>>),
    Flat(Vec<f32>),
}

impl Noise {
    fn flatten(self) -> Vec<f32> {
        match self {
            Noise::Rows(r) => r.into_iter().flatten().collect(),
            Noise::Flat(f) => f,
        }
    }
}

impl ImageBody {
    fn into_input(self, i: usize) -> ServeResult<ImageInput> {
        let f = |k: &str| format!("images[{i}].{k}");
        let need = |v: Option<usize>, k: &str| v.ok_or_else(|| ServeError::invalid(f(k), "required with `raw`"));
        match (self.png, self.jpeg, self.raw) {
            (Some(p), None, None) => Ok(ImageInput::Encoded { format: Some(ImageFormat::Png), data: base64_field(&p, &f("png"))? }),
            (None, Some(j), None) => Ok(ImageInput::Encoded { format: Some(ImageFormat::Jpeg), data: base64_field(&j, &f("jpeg"))? }),
            (None, None, Some(r)) => Ok(ImageInput::Raw {
                data: base64_field(&r, &f("raw"))?,
                height: need(self.height, "height")?,
                width: need(self.width, "width")?,
                channels: self.channels.unwrap_or(3),
            }),
            _ => Err(ServeError::invalid(format!("images[{i}]"), "give exactly one of `png`, `jpeg`, `raw`")),
        }
    }
}

impl PredictBody {
    fn into_input(self) -> ServeResult<(Option<String>, RequestInput)> {
        let images = self.images.into_iter().enumerate().map(|(i, im)| im.into_input(i)).collect::<ServeResult<Vec<_>>>()?;
        let input = RequestInput {
            instruction: self.instruction,
            images,
            proprio: self.proprio,
            uaor: self.uaor,
            trace: self.trace,
            seed: self.seed,
            center_crop: self.center_crop,
            noise: self.noise.map(Noise::flatten).unwrap_or_default(),
            steps: self.steps,
            guidance: self.guidance,
            timeline: TimelineInput {
                timestep: self.timestep,
                delay_steps: self.delay_steps,
                control_hz: self.control_hz,
                prev_actions: self.prev_actions,
                crossfade: self.crossfade,
                rtc: self.rtc,
            },
        };
        Ok((self.model, input))
    }
}

fn answer_json(a: &Answer) -> Value {
    let p = &a.prediction;
    let t = &a.timing;
    let mut body = json!({
        "model": a.model,
        "actions": p.actions,
        "shape": [p.actions.len(), a.info.action_dim],
        "timing_ms": {"queue": t.queue_ms, "preprocess": t.preprocess_ms, "model": t.model_ms, "total": t.total_ms},
        "batch_size": t.batch_size,
        "clipped": a.clipped,
        "uncertainty": a.certainty.json(),
        "needs_attention": a.certainty.needs_attention,
        "timeline": a.placement.json(),
    });
    if let Some(trace) = &p.trace {
        body["trace"] = serde_json::to_value(trace).unwrap_or(Value::Null);
    }
    body
}

async fn predict(State(app): State<Arc<App>>, headers: HeaderMap, body: Body) -> Result<Json<Value>, ServeError> {
    let bytes = read_body(&app, &headers, body).await?;
    let (model, input) = decode_predict_body(&bytes)?;
    let answer = app.predict(model.as_deref(), input, client_deadline(&headers)?, "rest").await?;
    Ok(Json(answer_json(&answer)))
}

fn state_json(name: &str, state: &ModelState) -> Value {
    match state {
        ModelState::Ready(info) => json!({"name": name, "state": "ready", "info": **info}),
        ModelState::Loading { stage } => json!({"name": name, "state": "loading", "stage": stage}),
        ModelState::Failed(msg) => json!({"name": name, "state": "failed", "error": crate::error::without_paths(msg)}),
    }
}

async fn list_models(State(app): State<Arc<App>>) -> Json<Value> {
    let models: Vec<Value> = app.engine.models().iter().map(|m| state_json(&m.name, &m.state())).collect();
    Json(json!({"models": models}))
}

async fn get_model(State(app): State<Arc<App>>, Path(name): Path<String>) -> Result<Json<Value>, ServeError> {
    let m = app.engine.get(Some(&name))?;
    Ok(Json(state_json(&m.name, &m.state())))
}

/// Open to probes; with auth on, only a token holder sees more than ready / not ready per model.
async fn readyz(State(app): State<Arc<App>>, headers: HeaderMap) -> (StatusCode, Json<Value>) {
    let full = app.is_authorized(headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()));
    let models: Vec<Value> = app
        .engine
        .models()
        .iter()
        .map(|m| {
            let state = m.state();
            if full {
                state_json(&m.name, &state)
            } else {
                json!({"name": m.name, "ready": matches!(state, ModelState::Ready(_))})
            }
        })
        .collect();
    let ready = app.engine.all_ready();
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(json!({"ready": ready, "models": models})))
}

async fn metrics(State(app): State<Arc<App>>) -> impl IntoResponse {
    let ready: Vec<(String, bool)> = app.engine.models().iter().map(|m| (m.name.clone(), matches!(m.state(), ModelState::Ready(_)))).collect();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], app.metrics.render(&ready))
}
