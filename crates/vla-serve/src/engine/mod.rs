//! The engine: one OS thread per model owns its `Policy`; handlers send jobs over a bounded
//! channel and await a oneshot reply. The thread micro-batches compatible jobs, skips those
//! whose caller left or whose deadline passed, and survives a panicking model.

#[cfg(feature = "fault-injection")]
pub mod fault;
pub mod metrics;
pub mod recent;
pub mod safety;
pub mod service;
pub mod timeline;
pub mod uncertainty;

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tokio::sync::oneshot;
use vla_models::policies::{Observation, Policy, PolicyInfo, PredictOptions, Prediction};

use crate::config::{Config, Limits, ModelConfig};
use crate::engine::metrics::Metrics;
use crate::engine::uncertainty::Certainty;
use crate::error::{Code, ServeError, ServeResult};

/// Where a model is in its life.
#[derive(Clone, Debug)]
pub enum ModelState {
    Loading { stage: String },
    Ready(Arc<PolicyInfo>),
    Failed(String),
}

/// Requests that may share a forward: the same instruction (so the same token count, hence
/// no padding) and the same image sizes and crop. Equal shapes keep every kernel's reduction
/// order per sample unchanged, so a batched answer is bit-identical to a solo one.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BatchKey {
    instruction: String,
    image_sizes: Vec<(usize, usize)>,
    center_crop: Option<bool>,
}

impl BatchKey {
    fn of(obs: &Observation, opts: &PredictOptions) -> Self {
        Self { instruction: obs.instruction.clone(), image_sizes: obs.images.iter().map(|im| (im.width, im.height)).collect(), center_crop: opts.center_crop }
    }
}

/// A computed answer with its timings.
#[derive(Debug)]
pub struct Reply {
    pub prediction: Prediction,
    pub queue: Duration,
    pub compute: Duration,
    pub batch_size: usize,
    /// Action values clamped into the declared bounds (`action_safety = "clip"`).
    pub clipped: usize,
    /// How sure the policy was (computed from the trace UaOR records anyway).
    pub certainty: crate::engine::uncertainty::Certainty,
}

struct Job {
    /// Instruction tokens: what makes one request cost more than another.
    cost: usize,
    obs: Observation,
    opts: PredictOptions,
    /// The caller asked for the trace (it may be recorded anyway, for metrics).
    want_trace: bool,
    key: BatchKey,
    enqueued: Instant,
    deadline: Option<Instant>,
    reply: oneshot::Sender<ServeResult<Reply>>,
}

/// A served model as handlers see it.
pub struct ModelHandle {
    pub name: String,
    /// Sessions on this model also answer the adaptive ensemble of recent chunks.
    pub ensemble: Option<crate::config::EnsembleConfig>,
    /// `uncertainty.alert`: the mean entropy above which answers need attention.
    pub alert: Option<f32>,
    /// How streams join this model's chunks (`[models.chunking]`, `[models.rtc]`).
    pub join: crate::request::chunking::JoinDefaults,
    /// Request latency, smoothed: streams that state no delay estimate theirs from it.
    pub latency: crate::engine::timeline::RunningLatency,
    state: RwLock<ModelState>,
    /// The model's tokenizer once loaded: instructions are measured before they queue.
    tokenizer: std::sync::OnceLock<Option<vla_models::checkpoint::Tokenizer>>,
    max_instruction_tokens: usize,
    /// `None` once shutting down: new jobs are refused.
    tx: Mutex<Option<Sender<Job>>>,
}

impl ModelHandle {
    pub fn state(&self) -> ModelState {
        self.state.read().unwrap_or_else(PoisonError::into_inner).clone()
    }

    fn set_state(&self, s: ModelState) {
        *self.state.write().unwrap_or_else(PoisonError::into_inner) = s;
    }

    /// The model's metadata, or 503 while it is not ready.
    pub fn info(&self) -> ServeResult<Arc<PolicyInfo>> {
        match self.state() {
            ModelState::Ready(info) => Ok(info),
            ModelState::Loading { stage } => Err(ServeError::new(Code::Unavailable, format!("model `{}` is loading ({stage})", self.name))),
            ModelState::Failed(msg) => Err(ServeError::new(Code::Unavailable, format!("model `{}` failed to load: {msg}", self.name))),
        }
    }

    /// Queues one request and awaits its answer. A full queue answers at once.
    pub async fn predict(&self, obs: Observation, opts: PredictOptions, deadline: Option<Instant>) -> ServeResult<Reply> {
        let (tx, rx) = oneshot::channel();
        let cost = self.instruction_tokens(&obs.instruction)?;
        let key = BatchKey::of(&obs, &opts);
        let want_trace = opts.trace;
        let job = Job { cost, obs, opts, want_trace, key, enqueued: Instant::now(), deadline, reply: tx };
        self.send(job)?;
        let answer = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx).await.map_err(|_| deadline_error())?,
            None => rx.await,
        };
        answer.map_err(|_| ServeError::internal("the engine dropped the request"))?
    }

    /// The instruction's length in tokens, refused over `max_instruction_tokens`: a long
    /// instruction costs every request queued behind it.
    fn instruction_tokens(&self, instruction: &str) -> ServeResult<usize> {
        let Some(Some(tokenizer)) = self.tokenizer.get() else { return Ok(instruction.len()) };
        let n = tokenizer.encode(instruction, false).map_err(|e| ServeError::invalid("instruction", format!("cannot be tokenized: {e}")))?.len();
        if n > self.max_instruction_tokens {
            let limit = self.max_instruction_tokens;
            return Err(ServeError::invalid("instruction", format!("{n} tokens; model `{}` takes at most {limit} (max_instruction_tokens)", self.name)));
        }
        Ok(n)
    }

    fn send(&self, job: Job) -> ServeResult<()> {
        let guard = self.tx.lock().unwrap_or_else(PoisonError::into_inner);
        let tx = guard.as_ref().ok_or_else(|| ServeError::new(Code::Unavailable, "the server is shutting down"))?;
        tx.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => ServeError::new(Code::ResourceExhausted, format!("model `{}`: queue is full, retry later", self.name)),
            TrySendError::Disconnected(_) => ServeError::new(Code::Unavailable, format!("model `{}` is not serving", self.name)),
        })
    }

    fn close(&self) {
        self.tx.lock().unwrap_or_else(PoisonError::into_inner).take();
    }
}

fn deadline_error() -> ServeError {
    ServeError::new(Code::DeadlineExceeded, "the deadline passed before the answer was ready")
}

/// All served models, in config order.
pub struct Engine {
    models: Vec<Arc<ModelHandle>>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

impl Engine {
    /// Starts one thread per model; each loads its model, then serves.
    pub fn start(cfg: &Config, metrics: Arc<Metrics>) -> anyhow::Result<Arc<Self>> {
        let mut models = Vec::new();
        let mut threads = Vec::new();
        for m in &cfg.models {
            let (tx, rx) = crossbeam_channel::bounded(cfg.limits.queue_depth);
            let handle = Arc::new(ModelHandle {
                name: m.name.clone(),
                ensemble: m.ensemble,
                alert: m.uncertainty.alert,
                join: crate::request::chunking::JoinDefaults { chunking: m.chunking, rtc: m.rtc },
                latency: Default::default(),
                state: RwLock::new(ModelState::Loading { stage: "queued".into() }),
                tokenizer: std::sync::OnceLock::new(),
                max_instruction_tokens: m.max_instruction_tokens,
                tx: Mutex::new(Some(tx)),
            });
            let worker = Worker { handle: handle.clone(), cfg: m.clone(), limits: cfg.limits.clone(), metrics: metrics.clone() };
            let thread = std::thread::Builder::new().name(format!("model-{}", m.name)).spawn(move || worker.run(rx))?;
            models.push(handle);
            threads.push(thread);
        }
        Ok(Arc::new(Self { models, threads: Mutex::new(threads) }))
    }

    pub fn models(&self) -> &[Arc<ModelHandle>] {
        &self.models
    }

    /// The named model; the only one when `name` is empty and one is served.
    pub fn get(&self, name: Option<&str>) -> ServeResult<&Arc<ModelHandle>> {
        match name.filter(|n| !n.is_empty()) {
            Some(n) => self.models.iter().find(|m| m.name == n).ok_or_else(|| {
                let known: Vec<&str> = self.models.iter().map(|m| m.name.as_str()).collect();
                ServeError { code: Code::NotFound, message: format!("no model `{n}` (serving: {})", known.join(", ")), field: Some("model".into()) }
            }),
            None if self.models.len() == 1 => Ok(&self.models[0]),
            None => Err(ServeError::invalid("model", "required: this server serves several models")),
        }
    }

    pub fn all_ready(&self) -> bool {
        self.models.iter().all(|m| matches!(m.state(), ModelState::Ready(_)))
    }

    /// Refuses new jobs; each thread finishes what it holds, then exits. Threads still
    /// loading are left to the process exit.
    pub fn shutdown(&self, wait: Duration) {
        for m in &self.models {
            m.close();
        }
        let threads = std::mem::take(&mut *self.threads.lock().unwrap_or_else(PoisonError::into_inner));
        let until = Instant::now() + wait;
        for t in threads {
            while !t.is_finished() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(10));
            }
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

/// The per-model thread.
struct Worker {
    handle: Arc<ModelHandle>,
    cfg: ModelConfig,
    limits: Limits,
    metrics: Arc<Metrics>,
}

impl Worker {
    fn run(self, rx: Receiver<Job>) {
        let stage = |s: &str| self.handle.set_state(ModelState::Loading { stage: s.into() });
        let policy = match crate::loader::load(&self.cfg, &stage) {
            Ok(p) => p,
            Err(e) => {
                let msg = format!("{e:#}");
                tracing::error!(model = %self.cfg.name, error = %msg, "model failed to load");
                // Clients see the state; the log above keeps the full paths.
                self.handle.set_state(ModelState::Failed(crate::error::without_paths(&msg)));
                return;
            }
        };
        if let Err(msg) = crate::engine::safety::check_bounds(policy.info()) {
            tracing::error!(model = %self.cfg.name, error = %msg, "model cannot be served safely");
            self.handle.set_state(ModelState::Failed(msg));
            return;
        }
        if let Err(msg) = crate::request::chunking::check_defaults(&self.handle.join, policy.info()) {
            tracing::error!(model = %self.cfg.name, error = %msg, "bad chunk-joining config");
            self.handle.set_state(ModelState::Failed(msg));
            return;
        }
        let _ = self.handle.tokenizer.set(policy.tokenizer().cloned());
        let mut info = policy.info().clone();
        // `/v1/models`, gRPC `ModelInfo` and the dashboard report the window requests get.
        info.default_uaor = info.default_uaor.map(|p| p.with_window_for(info.num_layers));
        self.handle.set_state(ModelState::Ready(Arc::new(info)));
        let mut batcher = Batcher { rx, pending: VecDeque::new(), limits: self.limits.clone() };
        while let Some(batch) = batcher.next() {
            self.run_batch(policy.as_ref(), batch);
        }
        tracing::info!(model = %self.cfg.name, "engine thread stopped");
    }

    /// Drops jobs nobody waits for any more, answers expired ones.
    fn live(&self, jobs: Vec<Job>) -> Vec<Job> {
        let now = Instant::now();
        jobs.into_iter()
            .filter_map(|j| {
                // Expiry first: a caller whose own deadline fired has gone away too.
                if j.deadline.is_some_and(|d| d <= now) {
                    self.metrics.dropped(&self.cfg.name, "deadline");
                    let _ = j.reply.send(Err(deadline_error()));
                    None
                } else if j.reply.is_closed() {
                    self.metrics.dropped(&self.cfg.name, "cancelled");
                    None
                } else {
                    Some(j)
                }
            })
            .collect()
    }

    fn run_batch(&self, policy: &dyn Policy, jobs: Vec<Job>) {
        let jobs = self.live(jobs);
        if jobs.is_empty() {
            return;
        }
        let start = Instant::now();
        let mut inputs = Vec::with_capacity(jobs.len());
        let mut waiting = Vec::with_capacity(jobs.len());
        let num_layers = policy.info().num_layers;
        for mut j in jobs {
            // Recorded for metrics and the answer's uncertainty whenever UaOR runs; stripped
            // below if not asked for.
            j.opts.trace |= j.opts.uaor.is_some();
            let uaor = j.opts.uaor.as_ref().map(|p| p.window_for(num_layers));
            let window = uaor.unwrap_or_else(|| uaor::Params::default().window_for(num_layers));
            waiting.push((j.reply, j.want_trace, start.duration_since(j.enqueued), window, uaor.is_some()));
            inputs.push((j.obs, j.opts));
        }
        let results = predict_isolated(policy, &inputs);
        let compute = start.elapsed();
        let queue: Vec<Duration> = waiting.iter().map(|w| w.2).collect();
        let alert = self.cfg.uncertainty.alert;
        self.metrics.batch(&self.cfg.name, inputs.len(), &queue, compute);
        let n = inputs.len();
        for ((reply, want_trace, queue, window, uaor_on), result) in waiting.into_iter().zip(results) {
            // The one gate every family's answer passes: finite, in bounds, or not sent.
            let answer = result.and_then(|mut prediction| {
                let clipped = crate::engine::safety::enforce(self.cfg.action_safety, policy.info(), &mut prediction.actions).inspect_err(|e| {
                    tracing::error!(model = %self.cfg.name, error = %e, "unsafe actions refused");
                    self.metrics.unsafe_actions(&self.cfg.name, "refused", 1);
                })?;
                self.metrics.unsafe_actions(&self.cfg.name, "clipped", clipped);
                Ok((prediction, clipped))
            });
            let answer = answer.map(|(mut prediction, clipped)| {
                if let Some(t) = &prediction.trace {
                    self.metrics.trace(&self.cfg.name, t);
                }
                let certainty = Certainty::assess(prediction.trace.as_ref(), window, uaor_on, alert);
                self.metrics.uncertainty(&self.cfg.name, &certainty);
                if !want_trace {
                    prediction.trace = None;
                }
                Reply { prediction, queue, compute, batch_size: n, clipped, certainty }
            });
            let _ = reply.send(answer);
        }
    }
}

/// Runs the batch; if it fails (bad input, a panic), each sample alone, so one bad request
/// cannot fail its batch-mates.
fn predict_isolated(policy: &dyn Policy, inputs: &[(Observation, PredictOptions)]) -> Vec<ServeResult<Prediction>> {
    match guarded_predict(policy, inputs) {
        Ok(preds) => preds.into_iter().map(Ok).collect(),
        Err(_) if inputs.len() > 1 => {
            inputs.chunks(1).map(|one| guarded_predict(policy, one).and_then(|mut p| p.pop().ok_or_else(|| ServeError::internal("no prediction")))).collect()
        }
        Err(e) => inputs.iter().map(|_| Err(e.clone())).collect(),
    }
}

/// `predict` with panics turned into internal errors and one answer per input checked
/// (each answer's values are checked by `safety::enforce`).
fn guarded_predict(policy: &dyn Policy, inputs: &[(Observation, PredictOptions)]) -> ServeResult<Vec<Prediction>> {
    let out = catch_unwind(AssertUnwindSafe(|| {
        #[cfg(feature = "fault-injection")]
        crate::engine::fault::before_predict(inputs);
        policy.predict(inputs)
    }))
    .map_err(|p| {
        let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
        tracing::error!(panic = %msg, "the model panicked; the engine keeps serving");
        ServeError::internal(format!("the model panicked: {msg}"))
    })?;
    let preds = out.map_err(ServeError::from)?;
    if preds.len() != inputs.len() {
        return Err(ServeError::internal(format!("the model returned {} answers for {} requests; nothing is sent", preds.len(), inputs.len())));
    }
    Ok(preds)
}

/// Collects up to `max_batch` jobs sharing a [`BatchKey`] within `batch_wait` of the first.
struct Batcher {
    rx: Receiver<Job>,
    /// Jobs received while gathering another key's batch; served first, in order.
    pending: VecDeque<Job>,
    limits: Limits,
}

impl Batcher {
    /// The next batch; `None` once the channel is closed and nothing is pending.
    fn next(&mut self) -> Option<Vec<Job>> {
        while self.pending.len() < self.limits.queue_depth {
            match self.rx.try_recv() {
                Ok(j) => self.pending.push_back(j),
                Err(_) => break,
            }
        }
        let first = match self.pick() {
            Some(j) => j,
            None => self.rx.recv().ok()?,
        };
        // A system BLAS picks kernels by row count: batch-mates would differ from solo runs in
        // rounding, so with one each request runs alone.
        let max = if vla_models::nn::blas::active() { 1 } else { self.limits.max_batch };
        let mut batch = vec![first];
        let mut i = 0;
        while i < self.pending.len() && batch.len() < max {
            if self.pending[i].key == batch[0].key {
                batch.extend(self.pending.remove(i));
            } else {
                i += 1;
            }
        }
        let until = Instant::now() + Duration::from_millis(self.limits.batch_wait_ms);
        while batch.len() < max && self.pending.len() < self.limits.queue_depth {
            match self.rx.recv_deadline(until) {
                Ok(j) if j.key == batch[0].key => batch.push(j),
                Ok(j) => self.pending.push_back(j),
                Err(_) => break,
            }
        }
        Some(batch)
    }

    /// The cheapest waiting job (fewest instruction tokens; the oldest among equals), so a
    /// burst of long requests cannot hold short ones past their deadline; but a job that has
    /// waited `MAX_SKIP` goes first, so long ones are not starved either (their deadline, 30 s
    /// by default, is far later).
    fn pick(&mut self) -> Option<Job> {
        const MAX_SKIP: Duration = Duration::from_secs(5);
        let oldest = self.pending.front()?;
        let at =
            if oldest.enqueued.elapsed() >= MAX_SKIP { 0 } else { self.pending.iter().enumerate().min_by_key(|(i, j)| (j.cost, *i)).map_or(0, |(i, _)| i) };
        self.pending.remove(at)
    }
}
