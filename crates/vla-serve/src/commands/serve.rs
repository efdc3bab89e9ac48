//! `vla-serve serve`: binds REST and gRPC, starts the engine, shuts down gracefully.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;

use crate::api::grpc::pb::policy_service_server::PolicyServiceServer;
use crate::api::grpc::{pb, GrpcService};
use crate::api::listen::{grpc_incoming, serve_http, Gate};
use crate::config::Config;
use crate::engine::metrics::Metrics;
use crate::engine::service::App;
use crate::engine::{Engine, ModelState};

/// How long in-flight work may take to finish after SIGTERM before the process exits anyway.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(15);
const POLICY_SERVICE: &str = "vla.v1.PolicyService";

#[derive(Args)]
pub struct ServeArgs {
    /// Serving config (TOML); without it, the built-in demo policy.
    #[arg(long, env = "VLA_SERVE_CONFIG")]
    config: Option<PathBuf>,
    /// REST listen address (overrides the config); port 0 picks a free port.
    #[arg(long, env = "VLA_SERVE_REST_ADDR")]
    rest_addr: Option<SocketAddr>,
    /// gRPC listen address (overrides the config); port 0 picks a free port.
    #[arg(long, env = "VLA_SERVE_GRPC_ADDR")]
    grpc_addr: Option<SocketAddr>,
    /// openpi-compatible websocket address (overrides the config); port 0 picks a free port.
    #[arg(long, env = "VLA_SERVE_OPENPI_ADDR")]
    openpi_addr: Option<SocketAddr>,
    /// Check the config and exit without loading models.
    #[arg(long)]
    check: bool,
}

fn config(a: &ServeArgs) -> anyhow::Result<Config> {
    let mut cfg = match &a.config {
        Some(path) => Config::load(path)?,
        None => Config::demo(),
    };
    if let Some(addr) = a.rest_addr {
        cfg.server.rest_addr = addr;
    }
    if let Some(addr) = a.grpc_addr {
        cfg.server.grpc_addr = addr;
    }
    if let Some(addr) = a.openpi_addr {
        cfg.server.openpi_addr = Some(addr);
    }
    Ok(cfg)
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let cfg = config(&a)?;
    if a.check {
        println!("config ok: {} model(s)", cfg.models.len());
        return Ok(());
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().thread_name("vla-serve-io").build()?;
    runtime.block_on(serve(cfg))
}

async fn serve(cfg: Config) -> anyhow::Result<()> {
    let rest = TcpListener::bind(cfg.server.rest_addr).await.with_context(|| format!("binding REST on {}", cfg.server.rest_addr))?;
    let grpc = TcpListener::bind(cfg.server.grpc_addr).await.with_context(|| format!("binding gRPC on {}", cfg.server.grpc_addr))?;
    let tls = match (&cfg.server.tls_cert, &cfg.server.tls_key) {
        (Some(cert), Some(key)) => Some(crate::tls::Tls::load(cert, key)?),
        _ => None,
    };
    let metrics = Arc::new(Metrics::default());
    let engine = Engine::start(&cfg, metrics.clone())?;
    let body_read_timeout = Duration::from_millis(cfg.server.body_read_timeout_ms);
    let app = Arc::new(App { engine: engine.clone(), metrics, limits: cfg.limits.clone(), auth_token: cfg.auth_token()?, body_read_timeout });
    let gate = Gate::new(&cfg.server);
    tokio::spawn(gate.clone().trim_after_floods());
    crate::request::configure_images(cfg.limits.max_image_pixels, cfg.limits.max_concurrent_decodes);
    let openpi = match cfg.server.openpi_addr {
        Some(addr) => Some(TcpListener::bind(addr).await.with_context(|| format!("binding the openpi endpoint on {addr}"))?),
        None => None,
    };
    let (rest_addr, grpc_addr) = (rest.local_addr()?, grpc.local_addr()?);
    let openpi_note = match &openpi {
        Some(l) => format!(" openpi={}", l.local_addr()?),
        None => String::new(),
    };
    // One parseable line on stdout: scripts and tests read the bound ports from it.
    println!("listening rest={rest_addr} grpc={grpc_addr}{openpi_note}{}", if tls.is_some() { " tls=on" } else { "" });
    tracing::info!(%rest_addr, %grpc_addr, models = cfg.models.len(), "serving; models load in the background");

    let (stop_tx, stop_rx) = watch::channel(false);
    tokio::spawn(wait_for_signal(stop_tx));
    let header_timeout = Duration::from_millis(cfg.server.header_read_timeout_ms);
    let rest_task = tokio::spawn(serve_rest(rest, app.clone(), tls.clone(), (gate.clone(), header_timeout), stop_rx.clone()));
    let grpc_task = tokio::spawn(serve_grpc(grpc, app.clone(), tls, (gate.clone(), &cfg.server).into(), stop_rx.clone()));
    if let Some(listener) = openpi {
        let router = crate::api::openpi::router(app.clone(), cfg.server.openpi_model.clone(), stop_rx.clone());
        // Sessions end themselves on stop (after their current answer); the drain covers REST/gRPC.
        tokio::spawn(serve_http(listener, router, gate.clone(), header_timeout, stop_rx.clone()));
    }
    tokio::select! {
        r = drain(rest_task, grpc_task, stop_rx) => r?,
        // Nothing can ever be served: fail start-up (exit 1) with each model's reason.
        reasons = every_model_failed(engine.clone()) => anyhow::bail!("no model could be loaded: {reasons}"),
    }
    tokio::task::spawn_blocking(move || engine.shutdown(Duration::from_secs(5))).await?;
    tracing::info!("drained; exiting");
    Ok(())
}

/// Resolves, with the reasons, once every model has failed to load; never while one loads or
/// serves. One failed model among others only shows in `/readyz` and the logs.
async fn every_model_failed(engine: Arc<Engine>) -> String {
    loop {
        let states: Vec<ModelState> = engine.models().iter().map(|m| m.state()).collect();
        if states.iter().any(|s| matches!(s, ModelState::Ready(_))) {
            return std::future::pending().await;
        }
        let reasons: Vec<String> = states
            .iter()
            .zip(engine.models())
            .filter_map(|(s, m)| match s {
                ModelState::Failed(msg) => Some(format!("model `{}`: {msg}", m.name)),
                _ => None,
            })
            .collect();
        if reasons.len() == states.len() {
            return reasons.join("; ");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits for both servers; once stopping, gives them `DRAIN_TIMEOUT`.
async fn drain(
    rest: tokio::task::JoinHandle<anyhow::Result<()>>,
    grpc: tokio::task::JoinHandle<anyhow::Result<()>>,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let both = async { (rest.await, grpc.await) };
    tokio::pin!(both);
    let deadline = async {
        let _ = stop.wait_for(|s| *s).await;
        tokio::time::sleep(DRAIN_TIMEOUT).await;
    };
    tokio::select! {
        (r, g) = &mut both => {
            r??;
            g??;
        }
        _ = deadline => tracing::warn!("drain timeout: exiting with requests or sessions still open"),
    }
    Ok(())
}

async fn wait_for_signal(stop: watch::Sender<bool>) {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    tracing::info!("shutdown requested: refusing new connections, draining in-flight requests");
    let _ = stop.send(true);
}

async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

async fn serve_rest(
    listener: TcpListener,
    app: Arc<App>,
    tls: Option<crate::tls::Tls>,
    limits: (Arc<Gate>, Duration),
    stop: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    let router = crate::api::rest::router(app);
    let (gate, header_timeout) = limits;
    match tls {
        Some(tls) => serve_http(tls.rest_listener(listener)?, router, gate, header_timeout, stop).await,
        None => serve_http(listener, router, gate, header_timeout, stop).await,
    }
    Ok(())
}

/// gRPC's connection settings from `[server]`.
struct GrpcLimits {
    gate: Arc<Gate>,
    idle: Duration,
    keepalive: Duration,
    open_reflection: bool,
}

impl From<(Arc<Gate>, &crate::config::ServerConfig)> for GrpcLimits {
    fn from((gate, s): (Arc<Gate>, &crate::config::ServerConfig)) -> Self {
        Self {
            gate,
            idle: Duration::from_millis(s.grpc_idle_timeout_ms),
            keepalive: Duration::from_millis(s.grpc_keepalive_ms),
            open_reflection: s.open_reflection,
        }
    }
}

/// The token check on a gRPC service; `open` lets everyone through.
fn token_check(app: Arc<App>, open: bool) -> impl Fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone {
    move |req: tonic::Request<()>| {
        if open {
            return Ok(req);
        }
        let header = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
        app.authorize(header).map(|()| req).map_err(tonic::Status::from)
    }
}

async fn serve_grpc(listener: TcpListener, app: Arc<App>, tls: Option<crate::tls::Tls>, limits: GrpcLimits, stop: watch::Receiver<bool>) -> anyhow::Result<()> {
    let open_reflection = limits.open_reflection;
    let limit = app.limits.max_request_bytes;
    let (health, health_svc) = tonic_health::server::health_reporter();
    health.set_service_status("", ServingStatus::NotServing).await;
    health.set_service_status(POLICY_SERVICE, ServingStatus::NotServing).await;
    tokio::spawn(report_readiness(health, app.engine.clone(), stop.clone()));
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let policy = PolicyServiceServer::new(GrpcService { app: app.clone() }).max_decoding_message_size(limit).max_encoding_message_size(limit);
    let policy = InterceptedService::new(policy, token_check(app.clone(), false));
    // Reflection lists the services and messages: behind the token too, unless opened.
    let reflection = InterceptedService::new(reflection, token_check(app.clone(), open_reflection));
    let reflection_alpha = InterceptedService::new(reflection_alpha, token_check(app.clone(), open_reflection));
    let mut builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(limits.keepalive))
        .http2_keepalive_timeout(Some(limits.keepalive.min(Duration::from_secs(10))));
    if let Some(tls) = &tls {
        builder = builder.tls_config(tls.grpc())?;
    }
    builder
        .layer(tower::util::MapResponseLayer::new(crate::api::transport::transport_refusals_as_client_errors))
        .add_service(health_svc)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(policy)
        .serve_with_incoming_shutdown(grpc_incoming(listener, limits.gate, limits.idle), stopped(stop))
        .await?;
    Ok(())
}

/// Flips gRPC health to SERVING once every model has loaded, and back when stopping.
async fn report_readiness(health: tonic_health::server::HealthReporter, engine: Arc<Engine>, mut stop: watch::Receiver<bool>) {
    let mut logged = false;
    loop {
        let stopping = *stop.borrow();
        let ready = engine.all_ready() && !stopping;
        let status = if ready { ServingStatus::Serving } else { ServingStatus::NotServing };
        health.set_service_status("", status).await;
        health.set_service_status(POLICY_SERVICE, status).await;
        if stopping {
            return;
        }
        if ready && !logged {
            tracing::info!("all models ready");
            logged = true;
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
            _ = stop.changed() => {}
        }
    }
}
