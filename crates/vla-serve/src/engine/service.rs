//! What every front end shares: the app state and the predict path (model lookup → decode
//! off the runtime → engine → timing and metrics).

use std::sync::Arc;
use std::time::{Duration, Instant};

use vla_models::policies::{PolicyInfo, Prediction};

use crate::config::Limits;
use crate::engine::metrics::Metrics;
use crate::engine::timeline::{join, Placement, Timeline};
use crate::engine::uncertainty::Certainty;
use crate::engine::{Engine, ModelHandle};
use crate::error::{Code, ServeError, ServeResult};
use crate::request::chunking::{plan, JoinPlan, Method};
use crate::request::{decode, RequestInput};
use vla_models::chunking::GuideRequest;
use vla_models::policies::PredictOptions;

pub struct App {
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    pub limits: Limits,
    pub auth_token: Option<String>,
    /// A request body that has not arrived by then is a 408.
    pub body_read_timeout: Duration,
}

/// Milliseconds per stage of one request.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timing {
    pub queue_ms: f64,
    pub preprocess_ms: f64,
    pub model_ms: f64,
    pub total_ms: f64,
    pub batch_size: usize,
}

pub struct Answer {
    pub model: String,
    pub info: Arc<PolicyInfo>,
    pub prediction: Prediction,
    pub timing: Timing,
    /// Action values the safety gate clamped into the declared bounds.
    pub clipped: usize,
    /// How sure the policy was; served with every answer.
    pub certainty: Certainty,
    /// Where the chunk sits on the robot's clock and how it was joined.
    pub placement: Placement,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl App {
    /// The deadline of a request: the client's, else the configured default.
    pub fn deadline(&self, client: Option<Duration>, start: Instant) -> Option<Instant> {
        let default = (self.limits.default_deadline_ms > 0).then(|| Duration::from_millis(self.limits.default_deadline_ms));
        client.or(default).map(|d| start + d)
    }

    /// Checks a presented bearer token against the configured one.
    pub fn authorize(&self, header: Option<&str>) -> ServeResult<()> {
        let Some(token) = &self.auth_token else { return Ok(()) };
        match header.and_then(bearer) {
            Some(t) if constant_time_eq(t.as_bytes(), token.as_bytes()) => Ok(()),
            Some(_) => Err(ServeError::new(Code::Unauthenticated, "invalid bearer token")),
            None => Err(ServeError::new(Code::Unauthenticated, "missing `authorization: Bearer <token>`")),
        }
    }

    /// Whether `header` carries the configured token (always true with auth off).
    pub fn is_authorized(&self, header: Option<&str>) -> bool {
        self.authorize(header).is_ok()
    }

    /// One stateless predict request from any front end; `api` labels metrics.
    pub async fn predict(&self, model: Option<&str>, input: RequestInput, client_deadline: Option<Duration>, api: &'static str) -> ServeResult<Answer> {
        self.predict_stream(model, input, client_deadline, api, &mut Timeline::default()).await
    }

    /// One request of a stream: its chunk is joined to the one `stream` sent last, and
    /// remembered for the next.
    pub async fn predict_stream(
        &self,
        model: Option<&str>,
        input: RequestInput,
        client_deadline: Option<Duration>,
        api: &'static str,
        stream: &mut Timeline,
    ) -> ServeResult<Answer> {
        let start = Instant::now();
        let label = model.filter(|m| !m.is_empty()).unwrap_or("").to_string();
        let mut guard = CancelGuard { app: self, model: self.model_label(&label), api, armed: true };
        let result = self.predict_inner(model, input, self.deadline(client_deadline, start), start, stream).await;
        guard.armed = false;
        let name = result.as_ref().map(|a| a.model.clone()).unwrap_or(guard.model.clone());
        let code = result.as_ref().map_or_else(|e| e.code.as_str(), |_| "ok");
        self.metrics.request(&name, api, code, start.elapsed());
        if let Err(e) = &result {
            tracing::debug!(model = %name, api, code, error = %e, "request failed");
        }
        result
    }

    /// Metrics label for a failed lookup: the only model, or what the client named.
    fn model_label(&self, asked: &str) -> String {
        match self.engine.get(Some(asked).filter(|s| !s.is_empty())) {
            Ok(m) => m.name.clone(),
            Err(_) => "unknown".into(),
        }
    }

    async fn predict_inner(
        &self,
        model: Option<&str>,
        mut input: RequestInput,
        deadline: Option<Instant>,
        start: Instant,
        stream: &mut Timeline,
    ) -> ServeResult<Answer> {
        let handle: Arc<ModelHandle> = self.engine.get(model)?.clone();
        let info = handle.info()?;
        let knobs = std::mem::take(&mut input.timeline);
        let committed = stream.committed(&handle.name, knobs.timestep.unwrap_or(0));
        let plan = plan(&knobs, &info, &handle.join, committed, handle.latency.seconds())?;
        let decode_info = info.clone();
        let (obs, opts) = tokio::task::spawn_blocking(move || decode(input, &decode_info))
            .await
            .map_err(|e| ServeError::internal(format!("request decoding failed: {e}")))??;
        let opts = with_guide(opts, &plan);
        let preprocess = start.elapsed();
        let mut reply = handle.predict(obs, opts, deadline).await?;
        handle.latency.observe(start.elapsed().as_secs_f64());
        let (joined, placement) = join(&plan, &reply.prediction.actions);
        reply.prediction.actions = joined.actions;
        stream.remember(&handle.name, plan.start_timestep, &reply.prediction.actions);
        let timing = Timing {
            queue_ms: ms(reply.queue),
            preprocess_ms: ms(preprocess),
            model_ms: ms(reply.compute),
            total_ms: ms(start.elapsed()),
            batch_size: reply.batch_size,
        };
        Ok(Answer { model: handle.name.clone(), info, prediction: reply.prediction, timing, clipped: reply.clipped, certainty: reply.certainty, placement })
    }
}

/// RTC hands the committed actions to the flow-matching head (a cross-fade needs nothing
/// from the model); with nothing committed there is nothing to guide toward.
fn with_guide(mut opts: PredictOptions, plan: &JoinPlan) -> PredictOptions {
    if let (Method::Rtc(r), false) = (plan.method, plan.prev.is_empty()) {
        let guide = GuideRequest {
            prev: plan.prev.clone(),
            delay: plan.delay,
            schedule: r.schedule,
            execution_horizon: r.execution_horizon,
            max_guidance: r.max_guidance,
        };
        opts.rtc = Some(guide);
    }
    opts
}

/// Counts a request whose caller went away (its future dropped) as `cancelled`.
struct CancelGuard<'a> {
    app: &'a App,
    model: String,
    api: &'static str,
    armed: bool,
}

impl Drop for CancelGuard<'_> {
    fn drop(&mut self) {
        if self.armed {
            self.app.metrics.request(&self.model, self.api, "cancelled", Duration::ZERO);
        }
    }
}

/// Compares without an early exit, so timing does not reveal the token's prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of an `Authorization: Bearer <token>` value; the scheme is case-insensitive
/// (RFC 7235), so `bearer` and `BEARER` work too.
fn bearer(header: &str) -> Option<&str> {
    let (scheme, token) = header.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start())
}

#[cfg(test)]
mod tests {
    use super::bearer;

    #[test]
    fn the_bearer_scheme_is_case_insensitive_and_nothing_else_passes() {
        for h in ["Bearer t0k", "bearer t0k", "BEARER  t0k"] {
            assert_eq!(bearer(h), Some("t0k"), "{h}");
        }
        for h in ["Basic t0k", "Bearert0k", "t0k", ""] {
            assert_eq!(bearer(h), None, "{h}");
        }
    }
}
