//! The serving config (TOML): listen addresses, models, limits, access. Unknown keys and
//! bad values fail at start with the file, the key and the reason.

use std::collections::HashSet;
use std::net::SocketAddr;
use std::path::Path;

use serde::Deserialize;

use crate::request::chunking::{ChunkingConfig, RtcOverrides};
use crate::request::overrides::{describe_param_error, UaorOverrides};

/// The checkpoint spec of the built-in demo policy (synthesized, random weights).
pub const DEMO_CHECKPOINT: &str = "builtin:demo";

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub server: ServerConfig,
    #[serde(default)]
    pub limits: Limits,
    pub models: Vec<ModelConfig>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    pub rest_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    /// Bearer token required on REST and gRPC (health, readiness and metrics stay open).
    pub auth_token: Option<String>,
    /// Name of an environment variable holding the token (keeps it out of the file).
    pub auth_token_env: Option<String>,
    /// PEM certificate chain and private key: both set = REST and gRPC speak TLS only.
    pub tls_cert: Option<std::path::PathBuf>,
    pub tls_key: Option<std::path::PathBuf>,
    /// openpi-compatible websocket endpoint (msgpack-numpy, `/healthz`); absent = off.
    pub openpi_addr: Option<SocketAddr>,
    /// The model it answers for (optional when one model is served).
    pub openpi_model: Option<String>,
    /// gRPC reflection without the token even when `auth_token` is set (default: it needs it).
    pub open_reflection: bool,
    /// Open connections on all listeners together, and per client address; over either,
    /// a new connection gets a fast refusal (HTTP: a JSON 503; gRPC: closed).
    pub max_connections: usize,
    pub max_connections_per_client: usize,
    /// HTTP: a request's headers must arrive within this, and a kept-alive connection must
    /// start its next request within it (hyper's one timer for both).
    pub header_read_timeout_ms: u64,
    /// HTTP: a request body must arrive within this.
    pub body_read_timeout_ms: u64,
    /// gRPC (and its TLS handshake): a connection that sends nothing for this long is closed;
    /// the server pings every `grpc_keepalive_ms`, so a live client always answers.
    pub grpc_idle_timeout_ms: u64,
    pub grpc_keepalive_ms: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            rest_addr: SocketAddr::from(([127, 0, 0, 1], 8000)),
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            auth_token: None,
            auth_token_env: None,
            tls_cert: None,
            tls_key: None,
            openpi_addr: None,
            openpi_model: None,
            open_reflection: false,
            max_connections: 1024,
            max_connections_per_client: 256,
            header_read_timeout_ms: 10_000,
            body_read_timeout_ms: 30_000,
            grpc_idle_timeout_ms: 60_000,
            grpc_keepalive_ms: 20_000,
        }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Largest REST body and gRPC message accepted.
    pub max_request_bytes: usize,
    /// Requests waiting per model before new ones get 429 / RESOURCE_EXHAUSTED.
    pub queue_depth: usize,
    pub max_batch: usize,
    /// How long the batcher waits for batch-mates after the first request.
    pub batch_wait_ms: u64,
    /// Applied when the client sets none; 0 = no deadline.
    pub default_deadline_ms: u64,
    /// Most pixels (width × height) one image may have, PNG and JPEG checked from the header
    /// before any pixel is decoded, raw from its shape; a larger image gets a 400. The default,
    /// 1280×1024 = 1310720, takes 720p and SXGA frames and keeps 16 concurrent requests of two
    /// such images under 512 MB of decode and queue memory (each side is also capped at 4096).
    pub max_image_pixels: std::num::NonZeroU64,
    /// PNG/JPEG images decoded at once across all requests; the others wait their turn, so
    /// decode buffers stay bounded under a burst.
    pub max_concurrent_decodes: std::num::NonZeroUsize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_request_bytes: 16 << 20,
            queue_depth: 64,
            max_batch: 8,
            batch_wait_ms: 2,
            default_deadline_ms: 30_000,
            max_image_pixels: crate::request::DEFAULT_MAX_IMAGE_PIXELS,
            max_concurrent_decodes: crate::request::DEFAULT_MAX_CONCURRENT_DECODES,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
pub enum Family {
    #[serde(rename = "openvla-oft")]
    OpenvlaOft,
    #[serde(rename = "pi0")]
    Pi0,
    #[serde(rename = "cogact")]
    Cogact,
    #[serde(rename = "llava-vla")]
    LlavaVla,
}

impl Family {
    pub fn as_str(self) -> &'static str {
        match self {
            Family::OpenvlaOft => "openvla-oft",
            Family::Pi0 => "pi0",
            Family::Cogact => "cogact",
            Family::LlavaVla => "llava-vla",
        }
    }
}

/// A model's dtype, as configs (`dtype = "bf16"`) and flags (`--dtype bf16`) name it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DtypeName {
    #[default]
    F32,
    Bf16,
    F16,
}

impl DtypeName {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            DtypeName::F32 => candle_core::DType::F32,
            DtypeName::Bf16 => candle_core::DType::BF16,
            DtypeName::F16 => candle_core::DType::F16,
        }
    }
}

/// What to do with a finite action outside the declared bounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ActionSafety {
    /// Clamp it to the nearest bound and report how many values were clamped.
    #[default]
    Clip,
    /// Send no actions: answer an internal error naming the value and its bounds.
    Refuse,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub name: String,
    /// Checked against the checkpoint's `config.json`; `None` = detect.
    pub family: Option<Family>,
    /// A directory, `hf://org/repo[@rev]`, or `builtin:demo`.
    pub checkpoint: String,
    #[serde(default)]
    pub dtype: DtypeName,
    /// `cpu`, `cuda`, `cuda:N`.
    #[serde(default = "default_device")]
    pub device: String,
    pub unnorm_key: Option<String>,
    pub center_crop: Option<bool>,
    pub num_images: Option<usize>,
    /// The model's default UaOR settings; absent = on with the spec defaults.
    #[serde(default)]
    pub uaor: UaorOverrides,
    /// Finite actions outside the checkpoint's declared bounds: `clip` (default) or `refuse`.
    /// Non-finite actions are always refused.
    #[serde(default)]
    pub action_safety: ActionSafety,
    /// A `tokenizer.json`, a directory holding one, or `hf://org/repo`, for checkpoints that
    /// ship none (CogACT's official repos); absent = the checkpoint's own.
    pub tokenizer: Option<String>,
    /// LLaVA-VLA: CALVIN's `statistics.yaml`, a directory holding one, or `hf://org/repo`
    /// (the official checkpoint ships none); absent = the checkpoint's own.
    pub statistics: Option<String>,
    /// CogACT: `DiT-S` / `DiT-B` / `DiT-L`, overriding the checkpoint's `action_model_type`.
    pub action_model_type: Option<String>,
    /// Opt-in approximation: UaOR's logit lens through an LM-head copy in this dtype (`bf16`
    /// halves the bytes the lens reads; for GPUs: candle's CPU bf16 GEMV is slower than f32,
    /// see BENCHMARKS.md for both that and the entropy deviation).
    pub lens_dtype: Option<DtypeName>,
    /// Per-session adaptive action ensemble (CogACT on SIMPLER); absent = off.
    pub ensemble: Option<EnsembleConfig>,
    /// Longest instruction accepted, in the model's own tokens; longer ones get a 400 before
    /// they queue. The default fits the training data: LIBERO, SIMPLER, CALVIN and DROID
    /// instructions are under 40 tokens, and π0's tokenizer keeps 48 in all.
    #[serde(default = "default_max_instruction_tokens")]
    pub max_instruction_tokens: usize,
    /// Load a checkpoint that holds tensors the config does not use (say, a `config.json` cut
    /// to fewer layers on purpose), with a warning. Off: the load fails naming them, since a
    /// config that disagrees with its weights serves a different model.
    #[serde(default)]
    pub allow_unused_weights: bool,
    /// The uncertainty every answer carries: when an answer asks for attention.
    #[serde(default)]
    pub uncertainty: UncertaintyConfig,
    /// How streams join this model's chunks: control rate, cross-fade.
    #[serde(default)]
    pub chunking: ChunkingConfig,
    /// π0: real-time-chunking guidance toward the committed actions; absent = off.
    pub rtc: Option<RtcOverrides>,
}

/// `[models.uncertainty]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UncertaintyConfig {
    /// An answer whose mean Action Entropy is above this says `needs_attention: true` and
    /// counts in `vla_uncertainty_alerts_total`; absent = never.
    pub alert: Option<f32>,
}

fn default_max_instruction_tokens() -> usize {
    64
}

/// SimplerEnv's adaptive ensemble: each Session step also carries the weighted average of
/// the current step's predictions from the last `horizon` chunks.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleConfig {
    /// Chunks kept (SimplerEnv: 7 on WidowX/Bridge, 2 on the Google robot).
    pub horizon: usize,
    /// Weight sharpness: `exp(alpha * cosine similarity)` (SimplerEnv: 0.1).
    #[serde(default = "default_ensemble_alpha")]
    pub alpha: f64,
}

fn default_ensemble_alpha() -> f64 {
    0.1
}

fn default_device() -> String {
    "cpu".into()
}

/// A device a config may name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceName {
    Cpu,
    Cuda(usize),
}

pub fn parse_device(s: &str) -> Result<DeviceName, String> {
    match s {
        "cpu" => Ok(DeviceName::Cpu),
        "cuda" => Ok(DeviceName::Cuda(0)),
        other => {
            other.strip_prefix("cuda:").and_then(|n| n.parse().ok()).map(DeviceName::Cuda).ok_or_else(|| format!("`{other}` is not one of cpu, cuda, cuda:N"))
        }
    }
}

impl ModelConfig {
    /// The model's default UaOR parameters (`None` = off).
    pub fn default_uaor(&self) -> Result<Option<uaor::Params>, crate::error::ServeError> {
        self.uaor.model_defaults()
    }
}

impl Config {
    /// The zero-config setup: the demo policy on the default addresses.
    pub fn demo() -> Self {
        Self {
            server: ServerConfig::default(),
            limits: Limits::default(),
            models: vec![ModelConfig {
                name: "demo".into(),
                family: Some(Family::OpenvlaOft),
                checkpoint: DEMO_CHECKPOINT.into(),
                dtype: DtypeName::F32,
                device: default_device(),
                unnorm_key: None,
                center_crop: None,
                num_images: Some(2),
                uaor: UaorOverrides::default(),
                action_safety: ActionSafety::Clip,
                tokenizer: None,
                statistics: None,
                ensemble: None,
                action_model_type: None,
                lens_dtype: None,
                max_instruction_tokens: default_max_instruction_tokens(),
                allow_unused_weights: false,
                uncertainty: UncertaintyConfig::default(),
                chunking: ChunkingConfig::default(),
                rtc: None,
            }],
        }
    }

    /// Reads and checks `path`; every error names the file and the key.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let de = toml::de::Deserializer::parse(text).map_err(|e| e.to_string())?;
        let cfg: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| text.bytes().take(s.start).filter(|b| *b == b'\n').count() + 1);
            let at = line.map(|l| format!(" (line {l})")).unwrap_or_default();
            format!("key `{key}`{at}: {}", inner.message())
        })?;
        cfg.check()?;
        Ok(cfg)
    }

    fn check(&self) -> Result<(), String> {
        let l = &self.limits;
        for (key, v) in [("limits.max_request_bytes", l.max_request_bytes), ("limits.queue_depth", l.queue_depth), ("limits.max_batch", l.max_batch)] {
            if v == 0 {
                return Err(format!("key `{key}`: must be at least 1"));
            }
        }
        if self.server.tls_cert.is_some() != self.server.tls_key.is_some() {
            return Err("key `server.tls_cert` / `server.tls_key`: give both or neither".into());
        }
        if self.models.is_empty() {
            return Err("key `models`: at least one model is required".into());
        }
        if let Some(m) = &self.server.openpi_model {
            if !self.models.iter().any(|x| &x.name == m) {
                return Err(format!("key `server.openpi_model`: no model named `{m}`"));
            }
        } else if self.server.openpi_addr.is_some() && self.models.len() > 1 {
            return Err("key `server.openpi_model`: required with `openpi_addr` when several models are served".into());
        }
        let mut names = HashSet::new();
        for (i, m) in self.models.iter().enumerate() {
            let key = format!("models[{i}]");
            if m.name.is_empty() || !names.insert(m.name.as_str()) {
                return Err(format!("key `{key}.name`: `{}` is empty or not unique", m.name));
            }
            parse_device(&m.device).map_err(|e| format!("key `{key}.device`: {e}"))?;
            if m.num_images == Some(0) {
                return Err(format!("key `{key}.num_images`: must be at least 1"));
            }
            if let Some(e) = m.ensemble {
                if e.horizon == 0 || !e.alpha.is_finite() {
                    return Err(format!("key `{key}.ensemble`: horizon {} must be >= 1 and alpha {} finite", e.horizon, e.alpha));
                }
            }
            if let Some(hz) = m.chunking.control_hz.filter(|hz| !hz.is_finite() || *hz <= 0.0) {
                return Err(format!("key `{key}.chunking.control_hz`: must be finite and > 0, got {hz}"));
            }
            if let Some(b) = m.rtc.and_then(|r| r.max_guidance).filter(|b| !b.is_finite() || *b < 0.0) {
                return Err(format!("key `{key}.rtc.max_guidance`: must be finite and >= 0, got {b}"));
            }
            if let Some(a) = m.uncertainty.alert.filter(|a| !(0.0..=1.0).contains(a)) {
                return Err(format!("key `{key}.uncertainty.alert`: {a} is outside [0, 1] (entropies are normalized)"));
            }
            m.default_uaor().map_err(|e| format!("key `{}`", describe_param_error(&format!("{key}.uaor"), e)))?;
        }
        Ok(())
    }

    /// The bearer token, from the file or the environment variable it names.
    pub fn auth_token(&self) -> anyhow::Result<Option<String>> {
        if let Some(var) = &self.server.auth_token_env {
            let token = std::env::var(var).map_err(|_| anyhow::anyhow!("server.auth_token_env: environment variable `{var}` is not set"))?;
            return Ok(Some(token));
        }
        Ok(self.server.auth_token.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_config_parses() -> Result<(), String> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let entries = std::fs::read_dir(&dir).map_err(|e| e.to_string())?;
        let mut count = 0;
        for entry in entries {
            let path = entry.map_err(|e| e.to_string())?.path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let text = std::fs::read_to_string(&path).map_err(|e| e.to_string())?;
            let cfg = Config::parse(&text).map_err(|e| format!("{}: {e}", path.display()))?;
            assert!(!cfg.models.is_empty());
            count += 1;
        }
        assert!(count >= 9, "expected the demo and the paper configs, found {count}");
        Ok(())
    }

    #[test]
    fn binds_loopback_unless_configured() -> Result<(), String> {
        let minimal = Config::parse("[[models]]\nname = 'a'\ncheckpoint = 'x'\n")?;
        for cfg in [Config::demo(), minimal] {
            assert!(cfg.server.rest_addr.ip().is_loopback() && cfg.server.grpc_addr.ip().is_loopback(), "{:?}", cfg.server);
            assert!(cfg.server.tls_cert.is_none() && cfg.server.auth_token.is_none());
        }
        let open = Config::parse("[server]\nrest_addr = '0.0.0.0:8000'\n[[models]]\nname = 'a'\ncheckpoint = 'x'\n")?;
        assert!(!open.server.rest_addr.ip().is_loopback());
        let e = Config::parse("[server]\ntls_cert = 'c.pem'\n[[models]]\nname = 'a'\ncheckpoint = 'x'\n").err().unwrap_or_default();
        assert!(e.contains("server.tls_key"), "{e}");
        Ok(())
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = Config::parse("[[models]]\nname='a'\ncheckpoint='x'\ngama=0.5\n").err().unwrap_or_default();
        assert!(e.contains("models[0]") && e.contains("gama"), "{e}");
        let e = Config::parse("[[models]]\nname='a'\ncheckpoint='x'\n[models.uaor]\ngamma=2.0\n").err().unwrap_or_default();
        assert!(e.contains("models[0].uaor.gamma"), "{e}");
        let e = Config::parse("[limits]\nmax_batch=0\n[[models]]\nname='a'\ncheckpoint='x'\n").err().unwrap_or_default();
        assert!(e.contains("limits.max_batch"), "{e}");
        let e = Config::parse("[[models]]\nname='a'\ncheckpoint='x'\ndevice='tpu'\n").err().unwrap_or_default();
        assert!(e.contains("models[0].device"), "{e}");
    }

    #[test]
    fn paper_settings_carry_their_gamma() -> Result<(), String> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let text = std::fs::read_to_string(dir.join("oft-libero-object.toml")).map_err(|e| e.to_string())?;
        let cfg = Config::parse(&text)?;
        let p = cfg.models[0].default_uaor().map_err(|e| e.to_string())?.ok_or("uaor off")?;
        assert_eq!((p.gamma, p.alpha), (0.80, 0.05));
        assert_eq!(cfg.models[0].unnorm_key.as_deref(), Some("libero_object_no_noops"));
        Ok(())
    }
}
