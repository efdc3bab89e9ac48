//! The web dashboard: a page at `/` (assets compiled into the binary, no CDN) that polls
//! `GET /v1/dashboard` for each model's recent traces, per-layer trigger rate, latency
//! histogram and UaOR defaults, and sends test requests to `/v1/predict`.

use std::sync::Arc;

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use serde_json::{json, Value};

use crate::engine::service::App;
use crate::engine::uncertainty::short;
use crate::engine::ModelState;

const INDEX_HTML: &str = include_str!("../../assets/dashboard/index.html");
const APP_JS: &str = include_str!("../../assets/dashboard/app.js");
const STYLE_CSS: &str = include_str!("../../assets/dashboard/style.css");

/// The page and its assets (open, like `/healthz`: they hold no data).
pub fn pages() -> Router<Arc<App>> {
    Router::new()
        .route("/", get(|| async { ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], INDEX_HTML) }))
        .route("/dashboard/app.js", get(|| async { ([(header::CONTENT_TYPE, "text/javascript; charset=utf-8")], APP_JS) }))
        .route("/dashboard/style.css", get(|| async { ([(header::CONTENT_TYPE, "text/css; charset=utf-8")], STYLE_CSS) }))
}

/// `GET /v1/dashboard`: everything the page draws, per model.
pub async fn stats(State(app): State<Arc<App>>) -> impl IntoResponse {
    let models: Vec<Value> = app.engine.models().iter().map(|m| model_json(&app, &m.name, &m.state())).collect();
    Json(json!({"models": models}))
}

fn model_json(app: &App, name: &str, state: &ModelState) -> Value {
    let usage = app.metrics.usage(name);
    let mut v = json!({
        "name": name,
        "recent": app.metrics.recent.of(name),
        "samples": usage.samples,
        "injections": usage.injections,
        "alerts": {"count": usage.alerts, "recent": usage.recent_alerts},
        "latency": {"bounds_s": usage.latency_bounds, "counts": usage.latency_counts, "count": usage.latency_count, "sum_s": usage.latency_sum},
    });
    match state {
        ModelState::Ready(info) => {
            v["state"] = json!("ready");
            v["info"] = json!({"family": info.family, "num_layers": info.num_layers, "image_size": info.image_size, "cameras": info.cameras, "proprio_dim": info.proprio_dim, "horizon": info.horizon, "action_dim": info.action_dim});
            v["uaor"] = info.default_uaor.as_ref().map_or(
                json!({"enabled": false}),
                |p| json!({"enabled": true, "gamma": short(p.gamma), "alpha": short(p.alpha), "trigger": p.trigger, "window": p.window_for(info.num_layers)}),
            );
            v["alerts"]["threshold"] = json!(app.engine.get(Some(name)).ok().and_then(|m| m.alert).map(short));
        }
        ModelState::Loading { stage } => v["state"] = json!(format!("loading ({stage})")),
        ModelState::Failed(msg) => v["state"] = json!(format!("failed: {msg}")),
    }
    v
}
