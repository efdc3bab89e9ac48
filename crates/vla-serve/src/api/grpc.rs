//! The gRPC front end (`vla.v1.PolicyService`): wire messages ⇄ the shared request types.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use vla_models::policies::{PolicyInfo, PolicyTrace};

use vla_models::ensemble::AdaptiveEnsembler;

use crate::config::EnsembleConfig;
use crate::engine::service::{Answer, App};
use crate::engine::timeline::{Placement, Timeline};
use crate::engine::uncertainty::Certainty;
use crate::engine::ModelState;
use crate::error::{ServeError, ServeResult};
use crate::request::chunking::{CrossfadeOverrides, RtcOverrides, TimelineInput};
use crate::request::overrides::{MemoryOverride, TriggerName, UaorOverrides};
use crate::request::{ImageFormat, ImageInput, RequestInput};
use vla_models::chunking::Schedule;

pub mod pb {
    tonic::include_proto!("vla.v1");
    /// For server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("vla_v1_descriptor");
}

use pb::policy_service_server::PolicyService;

pub struct GrpcService {
    pub app: Arc<App>,
}

/// Answering this much before the client's deadline lets our DEADLINE_EXCEEDED win over
/// tonic's own timeout layer, which would answer CANCELLED at the same instant.
const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// The client's `grpc-timeout` header (`<digits><unit>`, units H M S m u n), less the margin.
fn client_timeout<T>(req: &Request<T>) -> Option<Duration> {
    header_timeout(req).map(|d| d.saturating_sub(DEADLINE_MARGIN))
}

fn header_timeout<T>(req: &Request<T>) -> Option<Duration> {
    let v = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = num.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn enum_value<E: TryFrom<i32>>(v: i32, field: &str) -> ServeResult<E> {
    E::try_from(v).map_err(|_| ServeError::invalid(field, format!("unknown enum value {v}")))
}

fn trigger_name(t: pb::Trigger) -> Option<TriggerName> {
    match t {
        pb::Trigger::Unspecified => None,
        pb::Trigger::Entropy => Some(TriggerName::Entropy),
        pb::Trigger::All => Some(TriggerName::All),
        pb::Trigger::Random => Some(TriggerName::Random),
        pb::Trigger::None => Some(TriggerName::None),
    }
}

fn wire_trigger(t: TriggerName) -> pb::Trigger {
    match t {
        TriggerName::Entropy => pb::Trigger::Entropy,
        TriggerName::All => pb::Trigger::All,
        TriggerName::Random => pb::Trigger::Random,
        TriggerName::None => pb::Trigger::None,
    }
}

fn extractor(e: pb::Extractor) -> Option<uaor::Extractor> {
    match e {
        pb::Extractor::Unspecified => None,
        pb::Extractor::Retrieval => Some(uaor::Extractor::Retrieval),
        pb::Extractor::MeanPool => Some(uaor::Extractor::MeanPool),
    }
}

fn wire_extractor(e: uaor::Extractor) -> pb::Extractor {
    match e {
        uaor::Extractor::Retrieval => pb::Extractor::Retrieval,
        uaor::Extractor::MeanPool => pb::Extractor::MeanPool,
    }
}

fn phi(p: pb::Phi) -> Option<uaor::Phi> {
    match p {
        pb::Phi::Unspecified => None,
        pb::Phi::Identity => Some(uaor::Phi::Identity),
        pb::Phi::Silu => Some(uaor::Phi::Silu),
    }
}

fn wire_phi(p: uaor::Phi) -> pb::Phi {
    match p {
        uaor::Phi::Identity => pb::Phi::Identity,
        uaor::Phi::Silu => pb::Phi::Silu,
    }
}

fn location(l: pb::Location) -> Option<uaor::Location> {
    match l {
        pb::Location::Unspecified => None,
        pb::Location::NextFfn => Some(uaor::Location::NextFfn),
        pb::Location::CurrentFfn => Some(uaor::Location::CurrentFfn),
        pb::Location::NextAttn => Some(uaor::Location::NextAttn),
        pb::Location::CurrentAttn => Some(uaor::Location::CurrentAttn),
    }
}

fn wire_location(l: uaor::Location) -> pb::Location {
    match l {
        uaor::Location::NextFfn => pb::Location::NextFfn,
        uaor::Location::CurrentFfn => pb::Location::CurrentFfn,
        uaor::Location::NextAttn => pb::Location::NextAttn,
        uaor::Location::CurrentAttn => pb::Location::CurrentAttn,
    }
}

fn opt_enum<E: TryFrom<i32>>(v: Option<i32>, field: &str) -> ServeResult<Option<E>> {
    v.map(|v| enum_value(v, field)).transpose()
}

fn overrides(u: pb::UaorOverrides) -> ServeResult<UaorOverrides> {
    Ok(UaorOverrides {
        enabled: u.enabled,
        gamma: u.gamma,
        alpha: u.alpha,
        top_k: u.top_k.map(|k| k as usize),
        trigger: opt_enum(u.trigger, "uaor.trigger")?.and_then(trigger_name),
        random_rate: u.random_rate,
        random_seed: u.random_seed,
        extractor: opt_enum(u.extractor, "uaor.extractor")?.and_then(extractor),
        phi: opt_enum(u.phi, "uaor.phi")?.and_then(phi),
        rescale: u.rescale,
        window: u.window.map(|w| [w.start as usize, w.end as usize]),
        latch: u.latch,
        location: opt_enum(u.location, "uaor.location")?.and_then(location),
        memory: u.memory.map(|m| MemoryOverride { vision: m.vision, proprio: m.proprio, instruction: m.instruction }),
    })
}

fn wire_window([start, end]: [usize; 2]) -> pb::LayerWindow {
    pb::LayerWindow { start: start as u32, end: end as u32 }
}

/// The overrides as the wire carries them (the client's side of [`overrides`]).
fn wire_overrides(u: &UaorOverrides) -> pb::UaorOverrides {
    pb::UaorOverrides {
        enabled: u.enabled,
        gamma: u.gamma,
        alpha: u.alpha,
        top_k: u.top_k.map(|k| k as u32),
        trigger: u.trigger.map(|t| wire_trigger(t) as i32),
        random_rate: u.random_rate,
        random_seed: u.random_seed,
        extractor: u.extractor.map(|e| wire_extractor(e) as i32),
        phi: u.phi.map(|p| wire_phi(p) as i32),
        rescale: u.rescale,
        window: u.window.map(wire_window),
        latch: u.latch,
        location: u.location.map(|l| wire_location(l) as i32),
        memory: u.memory.map(|m| pb::MemoryPartsOverride { vision: m.vision, proprio: m.proprio, instruction: m.instruction }),
    }
}

fn wire_image(im: &ImageInput) -> pb::Image {
    let data = match im {
        ImageInput::Encoded { format, data } => {
            let format = match format {
                None => pb::ImageFormat::Unspecified,
                Some(ImageFormat::Png) => pb::ImageFormat::Png,
                Some(ImageFormat::Jpeg) => pb::ImageFormat::Jpeg,
            };
            pb::image::Data::Encoded(pb::EncodedImage { format: format as i32, data: data.clone() })
        }
        ImageInput::Raw { data, height, width, channels } => {
            pb::image::Data::Raw(pb::RawImage { data: data.clone(), height: *height as u32, width: *width as u32, channels: *channels as u32 })
        }
    };
    pb::Image { data: Some(data) }
}

/// The shared request input as a wire observation for `model` (the client's side of
/// [`observation`]; `predict --server` sends it).
pub fn wire_observation(model: String, r: &RequestInput) -> pb::Observation {
    pb::Observation {
        model,
        instruction: r.instruction.clone(),
        images: r.images.iter().map(wire_image).collect(),
        proprio: r.proprio.clone(),
        uaor: Some(wire_overrides(&r.uaor)),
        trace: r.trace,
        seed: r.seed,
        center_crop: r.center_crop,
        noise: r.noise.clone(),
        steps: r.steps,
        guidance: r.guidance,
        ..Default::default()
    }
}

fn image(im: pb::Image, i: usize) -> ServeResult<ImageInput> {
    match im.data {
        Some(pb::image::Data::Encoded(e)) => {
            let format = match enum_value(e.format, &format!("images[{i}].format"))? {
                pb::ImageFormat::Unspecified => None,
                pb::ImageFormat::Png => Some(ImageFormat::Png),
                pb::ImageFormat::Jpeg => Some(ImageFormat::Jpeg),
            };
            Ok(ImageInput::Encoded { format, data: e.data })
        }
        Some(pb::image::Data::Raw(r)) => {
            Ok(ImageInput::Raw { data: r.data, height: r.height as usize, width: r.width as usize, channels: r.channels as usize })
        }
        None => Err(ServeError::invalid(format!("images[{i}]"), "neither `encoded` nor `raw` is set")),
    }
}

fn schedule(v: i32, field: &str) -> ServeResult<Option<Schedule>> {
    Ok(match enum_value(v, field)? {
        pb::Schedule::Unspecified => None,
        pb::Schedule::Zeros => Some(Schedule::Zeros),
        pb::Schedule::Ones => Some(Schedule::Ones),
        pb::Schedule::Linear => Some(Schedule::Linear),
        pb::Schedule::Exp => Some(Schedule::Exp),
    })
}

/// The timeline knobs of a wire observation; `prev_actions` come row-major.
fn timeline(o: &pb::Observation, action_dim: Option<usize>) -> ServeResult<TimelineInput> {
    let crossfade = o.crossfade.as_ref().map(|c| -> ServeResult<_> {
        Ok(CrossfadeOverrides { schedule: schedule(c.schedule, "crossfade.schedule")?, execution_horizon: c.execution_horizon.map(|s| s as usize) })
    });
    let rtc = o.rtc.as_ref().map(|r| -> ServeResult<_> {
        Ok(RtcOverrides {
            enabled: r.enabled,
            schedule: schedule(r.schedule, "rtc.schedule")?,
            max_guidance: r.max_guidance,
            execution_horizon: r.execution_horizon.map(|s| s as usize),
        })
    });
    let given = o.has_prev_actions || !o.prev_actions.is_empty();
    let prev_actions = given.then(|| rows(&o.prev_actions, action_dim)).transpose()?;
    Ok(TimelineInput {
        timestep: Some(o.timestep),
        delay_steps: o.delay_steps,
        control_hz: o.control_hz,
        prev_actions,
        crossfade: crossfade.transpose()?,
        rtc: rtc.transpose()?,
    })
}

/// Row-major values as rows of the model's action width.
fn rows(flat: &[f64], action_dim: Option<usize>) -> ServeResult<Vec<Vec<f64>>> {
    let width = action_dim.ok_or_else(|| ServeError::invalid("prev_actions", "the model's action dim is not known yet"))?;
    if !flat.len().is_multiple_of(width) {
        return Err(ServeError::invalid("prev_actions", format!("{} values is not a whole number of rows of {width} (the action dim)", flat.len())));
    }
    Ok(flat.chunks(width).map(<[f64]>::to_vec).collect())
}

/// The action width of the model a frame names, once it is ready.
fn action_dim(app: &App, model: &str) -> Option<usize> {
    app.engine.get(Some(model)).ok()?.info().ok().map(|i| i.action_dim)
}

/// A wire observation as the shared request input, and the model it names. `action_dim`
/// (the model's) shapes `prev_actions`.
pub fn observation(o: pb::Observation, action_dim: Option<usize>) -> ServeResult<(String, RequestInput)> {
    let timeline = timeline(&o, action_dim)?;
    let images = o.images.into_iter().enumerate().map(|(i, im)| image(im, i)).collect::<ServeResult<Vec<_>>>()?;
    let input = RequestInput {
        instruction: o.instruction,
        images,
        proprio: o.proprio,
        uaor: o.uaor.map(overrides).transpose()?.unwrap_or_default(),
        trace: o.trace,
        seed: o.seed,
        center_crop: o.center_crop,
        noise: o.noise,
        steps: o.steps,
        guidance: o.guidance,
        timeline,
    };
    Ok((o.model, input))
}

fn layer_traces(t: &uaor::Trace) -> Vec<pb::LayerTrace> {
    t.layers.iter().map(|l| pb::LayerTrace { layer: l.layer as u32, entropy: l.entropy, injected: l.injected, triggered: l.triggered }).collect()
}

fn trace(t: &PolicyTrace) -> pb::Trace {
    match t {
        PolicyTrace::Single(t) => pb::Trace { layers: layer_traces(t), steps: vec![] },
        PolicyTrace::Steps { steps } => pb::Trace { layers: vec![], steps: steps.iter().map(|s| pb::StepTrace { layers: layer_traces(s) }).collect() },
    }
}

pub fn chunk(a: &Answer, timestep: u64, timestamp: f64) -> pb::ActionChunk {
    let p = &a.prediction;
    let t = &a.timing;
    pb::ActionChunk {
        model: a.model.clone(),
        timestep,
        timestamp,
        actions: p.actions.iter().flatten().copied().collect(),
        shape: vec![p.actions.len() as u32, a.info.action_dim as u32],
        trace: p.trace.as_ref().map(trace),
        timing: Some(pb::Timing {
            queue_ms: t.queue_ms,
            preprocess_ms: t.preprocess_ms,
            model_ms: t.model_ms,
            total_ms: t.total_ms,
            batch_size: t.batch_size as u32,
        }),
        clipped: a.clipped as u32,
        ensembled_action: vec![],
        error: None,
        uncertainty: Some(uncertainty(&a.certainty)),
        needs_attention: a.certainty.needs_attention,
        timeline: Some(placement(&a.placement)),
    }
}

fn placement(p: &Placement) -> pb::ChunkTimeline {
    pb::ChunkTimeline {
        start_timestep: p.start_timestep,
        delay_steps: p.delay_steps as u32,
        delay_estimated: p.delay_estimated,
        frozen_steps: p.frozen_steps as u32,
        blended_steps: p.blended_steps as u32,
        join: p.join.into(),
    }
}

fn uncertainty(c: &Certainty) -> pb::Uncertainty {
    let s = c.summary;
    pb::Uncertainty {
        computed: s.is_some(),
        mean_entropy: s.map(|s| s.mean_entropy),
        max_entropy: s.map(|s| s.max_entropy),
        deciding_layers: s.map_or(0, |s| s.deciding_layers as u32),
        injected_layers: s.map_or(0, |s| s.injected_layers as u32),
        reason: c.reason().into(),
        alert: c.alert,
    }
}

fn params(p: Option<&uaor::Params>) -> pb::UaorParams {
    let Some(p) = p else { return pb::UaorParams { enabled: false, ..Default::default() } };
    let (random_rate, random_seed) = match p.trigger {
        uaor::Trigger::Random { rate, seed } => (rate, seed),
        _ => (0.0, 0),
    };
    pb::UaorParams {
        enabled: true,
        gamma: p.gamma,
        alpha: p.alpha,
        top_k: p.top_k as u32,
        trigger: wire_trigger(p.trigger.into()) as i32,
        random_rate,
        random_seed,
        extractor: wire_extractor(p.extractor) as i32,
        phi: wire_phi(p.phi) as i32,
        rescale: p.rescale,
        window: p.window.map(wire_window),
        latch: p.latch,
        location: wire_location(p.location) as i32,
        memory_vision: p.memory.vision,
        memory_proprio: p.memory.proprio,
        memory_instruction: p.memory.instruction,
    }
}

fn ready_info(name: &str, info: &PolicyInfo) -> pb::ModelInfo {
    pb::ModelInfo {
        name: name.into(),
        state: pb::ModelState::Ready as i32,
        state_message: String::new(),
        family: info.family.clone(),
        cameras: info.cameras.clone(),
        min_images: info.min_images.unwrap_or(info.cameras.len()) as u32,
        image_size: info.image_size as u32,
        proprio_dim: info.proprio_dim.map(|d| d as u32),
        action_dim: info.action_dim as u32,
        horizon: info.horizon as u32,
        num_layers: info.num_layers as u32,
        default_uaor: Some(params(info.default_uaor.as_ref())),
        action_low: info.action_low.clone(),
        action_high: info.action_high.clone(),
        sampling: info.sampling.as_ref().map(|s| pb::SamplingInfo {
            noise_shape: s.noise_shape.iter().map(|&n| n as u32).collect(),
            default_steps: s.default_steps as u32,
            max_steps: s.max_steps as u32,
            default_guidance: s.default_guidance,
        }),
    }
}

pub fn model_info(name: &str, state: &ModelState) -> pb::ModelInfo {
    let not_ready = |s: pb::ModelState, msg: &str| pb::ModelInfo { name: name.into(), state: s as i32, state_message: msg.into(), ..Default::default() };
    match state {
        ModelState::Ready(info) => ready_info(name, info),
        ModelState::Loading { stage } => not_ready(pb::ModelState::Loading, stage),
        ModelState::Failed(msg) => not_ready(pb::ModelState::Failed, msg),
    }
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<pb::ActionChunk, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for GrpcService {
    async fn predict(&self, req: Request<pb::PredictRequest>) -> Result<Response<pb::PredictResponse>, Status> {
        let timeout = client_timeout(&req);
        let obs = req.into_inner().observation.ok_or_else(|| ServeError::invalid("observation", "required"))?;
        let (timestep, timestamp) = (obs.timestep, obs.timestamp);
        let width = action_dim(&self.app, &obs.model);
        let (model, input) = observation(obs, width)?;
        let answer = self.app.predict(Some(&model), input, timeout, "grpc").await?;
        Ok(Response::new(pb::PredictResponse { chunk: Some(chunk(&answer, timestep, timestamp)) }))
    }

    type SessionStream = ChunkStream;

    async fn session(&self, req: Request<Streaming<pb::Observation>>) -> Result<Response<ChunkStream>, Status> {
        let mut inbound = req.into_inner();
        let app = self.app.clone();
        // In order, one at a time: a control loop waits for each chunk before the next frame.
        let out = async_stream(move |tx| async move {
            let mut state = SessionState::default();
            while let Some(next) = inbound.next().await {
                // A frame that fails is answered in the stream; only a broken stream ends it.
                let reply = match next {
                    // A client that hangs up mid-frame drops the frame's job: the engine skips
                    // a job nobody awaits.
                    Ok(obs) => tokio::select! {
                        c = session_frame(&app, obs, &mut state) => Ok(c),
                        _ = tx.closed() => break,
                    },
                    Err(status) => Err(status),
                };
                let broken = reply.is_err();
                if tx.send(reply).await.is_err() || broken {
                    break;
                }
            }
        });
        Ok(Response::new(out))
    }

    async fn list_models(&self, _req: Request<pb::ListModelsRequest>) -> Result<Response<pb::ListModelsResponse>, Status> {
        let models = self.app.engine.models().iter().map(|m| model_info(&m.name, &m.state())).collect();
        Ok(Response::new(pb::ListModelsResponse { models }))
    }

    async fn get_model_info(&self, req: Request<pb::GetModelInfoRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        let name = req.into_inner().name;
        let m = self.app.engine.get(Some(&name))?;
        Ok(Response::new(model_info(&m.name, &m.state())))
    }
}

/// One frame of a session: its chunk, or a chunk carrying the frame's error.
async fn session_frame(app: &App, obs: pb::Observation, state: &mut SessionState) -> pb::ActionChunk {
    let (timestep, timestamp, model) = (obs.timestep, obs.timestamp, obs.model.clone());
    match session_step(app, obs, state).await {
        Ok(c) => c,
        Err(e) => {
            tracing::debug!(model = %model, timestep, code = e.code.as_str(), error = %e, "session frame failed");
            pb::ActionChunk { model, timestep, timestamp, error: Some(frame_error(&e)), ..Default::default() }
        }
    }
}

fn frame_error(e: &ServeError) -> pb::FrameError {
    pb::FrameError { code: e.code.as_str().into(), message: e.to_string(), field: e.field.clone().unwrap_or_default() }
}

/// The stream's `grpc-timeout` bounds the whole session, so each frame gets the configured
/// default deadline.
async fn session_step(app: &App, obs: pb::Observation, state: &mut SessionState) -> ServeResult<pb::ActionChunk> {
    let (timestep, timestamp) = (obs.timestep, obs.timestamp);
    let width = action_dim(app, &obs.model);
    let (model, input) = observation(obs, width)?;
    let answer = app.predict_stream(Some(&model), input, None, "grpc_session", &mut state.timeline).await?;
    let mut c = chunk(&answer, timestep, timestamp);
    if let Some(cfg) = app.engine.get(Some(&answer.model))?.ensemble {
        c.ensembled_action = state.ensemble.push(&answer.model, cfg, timestep, answer.prediction.actions.clone())?;
    }
    Ok(c)
}

/// What a session remembers between frames.
#[derive(Default)]
struct SessionState {
    ensemble: SessionEnsemble,
    /// The last chunk sent and its start step, for joining the next.
    timeline: Timeline,
}

/// A session's adaptive ensemble: the recent chunks of the model it last served.
#[derive(Default)]
struct SessionEnsemble {
    state: Option<(String, AdaptiveEnsembler)>,
}

impl SessionEnsemble {
    /// Adds a chunk and returns the action to execute now. A new model or timestep 0 starts
    /// over: chunks of another episode must not be averaged in.
    fn push(&mut self, model: &str, cfg: EnsembleConfig, timestep: u64, chunk: Vec<Vec<f64>>) -> ServeResult<Vec<f64>> {
        let fresh = timestep == 0 || self.state.as_ref().is_none_or(|(m, _)| m != model);
        if fresh {
            let e = AdaptiveEnsembler::new(cfg.horizon, cfg.alpha).map_err(|e| ServeError::internal(e.to_string()))?;
            self.state = Some((model.to_string(), e));
        }
        let (_, e) = self.state.as_mut().ok_or_else(|| ServeError::internal("no ensemble state"))?;
        e.push(chunk).map_err(ServeError::from)
    }
}

/// A stream fed by a spawned task; the task ends when the client stops reading.
fn async_stream<F, Fut>(f: F) -> ChunkStream
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::ActionChunk, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tokio::spawn(f(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::request::overrides::MemoryOverride;

    /// The client's conversion and the server's are inverses: what `predict --server` sends
    /// is what the server decodes, field for field.
    #[test]
    fn overrides_cross_the_wire_unchanged() -> ServeResult<()> {
        let full = UaorOverrides {
            enabled: Some(true),
            gamma: Some(0.25),
            alpha: Some(0.125),
            top_k: Some(64),
            trigger: Some(TriggerName::Random),
            random_rate: Some(0.5),
            random_seed: Some(9),
            extractor: Some(uaor::Extractor::MeanPool),
            phi: Some(uaor::Phi::Silu),
            rescale: Some(false),
            window: Some([1, 3]),
            latch: Some(true),
            location: Some(uaor::Location::CurrentAttn),
            memory: Some(MemoryOverride { vision: Some(false), proprio: None, instruction: Some(true) }),
        };
        for o in [full, UaorOverrides::default(), UaorOverrides { enabled: Some(false), ..Default::default() }] {
            assert_eq!(overrides(wire_overrides(&o))?, o);
        }
        let input = RequestInput {
            instruction: "pick".into(),
            images: vec![
                ImageInput::Raw { data: vec![1, 2, 3], height: 1, width: 1, channels: 3 },
                ImageInput::Encoded { format: Some(ImageFormat::Jpeg), data: vec![9] },
            ],
            proprio: vec![0.5],
            seed: Some(4),
            steps: Some(3),
            ..Default::default()
        };
        let (model, back) = observation(wire_observation("m".into(), &input), Some(2))?;
        assert_eq!((model.as_str(), back.instruction, back.proprio, back.seed, back.steps), ("m", input.instruction, input.proprio, input.seed, input.steps));
        assert!(matches!(
            &back.images[..],
            [ImageInput::Raw { height: 1, width: 1, channels: 3, .. }, ImageInput::Encoded { format: Some(ImageFormat::Jpeg), .. }]
        ));
        Ok(())
    }
}
