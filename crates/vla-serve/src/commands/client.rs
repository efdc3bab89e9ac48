//! `vla-serve predict --server URL`: the offline command's flags, answered by a running
//! server over gRPC, printed exactly as the offline command prints.

use std::time::Duration;

use anyhow::Context;
use clap::Args;
use vla_models::policies::{PolicyTrace, Prediction};

use crate::api::grpc::pb;
use crate::api::grpc::pb::policy_service_client::PolicyServiceClient;
use crate::commands::predict::PredictArgs;

/// Flags that only the remote mode takes.
#[derive(Args)]
pub struct RemoteArgs {
    /// gRPC address of a running server, e.g. `http://127.0.0.1:50051`; without it, predict offline.
    #[arg(long)]
    pub server: Option<String>,
    /// Model name on the server (optional when it serves one).
    #[arg(long, requires = "server")]
    pub model: Option<String>,
    /// Bearer token, when the server requires one.
    #[arg(long, env = "VLA_SERVE_AUTH_TOKEN", hide_env_values = true, requires = "server")]
    pub auth_token: Option<String>,
    #[arg(long, default_value_t = 30_000, requires = "server")]
    pub timeout_ms: u64,
}

pub fn run(a: &PredictArgs, r: &RemoteArgs, server: &str) -> anyhow::Result<()> {
    anyhow::ensure!(a.unnorm_key.is_none(), "--unnorm-key is set in the server's config, not per request");
    anyhow::ensure!(a.action_safety.is_none(), "--action-safety is set in the server's config (`action_safety`), not per request");
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let pred = runtime.block_on(remote(a, r, server))?;
    crate::commands::predict::print(&pred, a.json)
}

/// The same request input offline `predict` decodes, on the wire.
fn observation(a: &PredictArgs, r: &RemoteArgs) -> anyhow::Result<pb::Observation> {
    let mut input = a.request()?;
    // The server checks the shape against the model's.
    input.noise = a.noise.as_deref().map(crate::commands::predict::read_npy_f32).transpose()?.map(|(_, v)| v).unwrap_or_default();
    Ok(crate::api::grpc::wire_observation(r.model.clone().unwrap_or_default(), &input))
}

/// What `--server` names: a gRPC endpoint; the usual mistake is the REST port or a REST URL.
const GRPC_HINT: &str =
    "--server takes the server's gRPC address (`grpc_addr`, default http://127.0.0.1:50051; `serve` prints it as `listening rest=… grpc=…`)";

async fn remote(a: &PredictArgs, r: &RemoteArgs, server: &str) -> anyhow::Result<Prediction> {
    let url = if server.contains("://") { server.to_string() } else { format!("http://{server}") };
    if let Some(path) = url.split("://").nth(1).and_then(|rest| rest.find('/').map(|i| &rest[i..])).filter(|p| *p != "/") {
        anyhow::bail!("--server {server}: `{path}` is a REST path; {GRPC_HINT}; REST clients POST to /v1/predict");
    }
    let mut client =
        PolicyServiceClient::connect(url.clone()).await.with_context(|| format!("connecting to {url} (is `vla-serve serve` running there? {GRPC_HINT})"))?;
    client = client.max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
    let mut req = tonic::Request::new(pb::PredictRequest { observation: Some(observation(a, r)?) });
    req.set_timeout(Duration::from_millis(r.timeout_ms));
    if let Some(token) = &r.auth_token {
        req.metadata_mut().insert("authorization", format!("Bearer {token}").parse().context("--auth-token is not a valid header value")?);
    }
    let resp = match client.predict(req).await {
        Ok(resp) => resp,
        Err(s) => return Err(answer_error(&url, server, s).await),
    };
    let chunk = resp.into_inner().chunk.context("the server sent no chunk")?;
    prediction(chunk)
}

/// A failed call, said plainly; a protocol failure from a REST port names the right flag.
async fn answer_error(url: &str, server: &str, s: tonic::Status) -> anyhow::Error {
    use tonic::Code;
    let protocol_failure = matches!(s.code(), Code::Unknown | Code::Internal | Code::Unavailable | Code::Unimplemented);
    if protocol_failure && answers_http1(url).await {
        return anyhow::anyhow!("--server {server} answers HTTP/1.1: that is the REST port, not gRPC ({}); {GRPC_HINT}", s.message());
    }
    anyhow::anyhow!("server answered {:?}: {}", s.code(), s.message())
}

/// Whether `url`'s host answers a plain HTTP/1.1 request (the REST server does; gRPC does not).
async fn answers_http1(url: &str) -> bool {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let Some(authority) = url.split("://").nth(1).map(|r| r.trim_end_matches('/')) else { return false };
    let probe = async {
        let mut conn = tokio::net::TcpStream::connect(authority).await.ok()?;
        conn.write_all(b"GET /healthz HTTP/1.1\r\nHost: probe\r\nConnection: close\r\n\r\n").await.ok()?;
        let mut head = [0u8; 8];
        conn.read_exact(&mut head).await.ok()?;
        Some(head.starts_with(b"HTTP/1."))
    };
    tokio::time::timeout(Duration::from_secs(2), probe).await.ok().flatten().unwrap_or(false)
}

fn prediction(c: pb::ActionChunk) -> anyhow::Result<Prediction> {
    let [rows, cols] = c.shape[..] else { anyhow::bail!("the server sent shape {:?}, not [horizon, dim]", c.shape) };
    anyhow::ensure!(cols > 0 && c.actions.len() == (rows * cols) as usize, "the server sent {} actions for shape {:?}", c.actions.len(), c.shape);
    let actions = c.actions.chunks(cols as usize).map(<[f64]>::to_vec).collect();
    Ok(Prediction { actions, trace: c.trace.map(trace) })
}

fn layers(l: Vec<pb::LayerTrace>) -> uaor::Trace {
    uaor::Trace {
        layers: l.into_iter().map(|l| uaor::LayerTrace { layer: l.layer as usize, entropy: l.entropy, triggered: l.triggered, injected: l.injected }).collect(),
    }
}

fn trace(t: pb::Trace) -> PolicyTrace {
    if t.steps.is_empty() {
        PolicyTrace::Single(layers(t.layers))
    } else {
        PolicyTrace::Steps { steps: t.steps.into_iter().map(|s| layers(s.layers)).collect() }
    }
}
