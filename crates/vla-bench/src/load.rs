//! `vla-bench load`: a bounded load test over loopback gRPC. Spawns a demo server (or
//! uses `--server`, which must be a loopback address), runs `--clients` concurrent control
//! loops of `--requests` `Predict` calls each, and prints one JSON line: answers by status
//! code, latency percentiles of the successful and of the refused calls, and throughput.
//! Every client stops after its requests, so the run ends by itself.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use serde_json::json;

use vla_serve::api::grpc::pb;
use vla_serve::api::grpc::pb::policy_service_client::PolicyServiceClient;

#[derive(Args, Clone, Debug)]
pub struct LoadArgs {
    /// Concurrent clients, each with its own connection.
    #[arg(long, default_value_t = 8)]
    pub clients: usize,
    /// Sequential `Predict` calls per client (the run sends clients × requests in all).
    #[arg(long, default_value_t = 500)]
    pub requests: usize,
    /// gRPC address of a running loopback server; without it a demo server is spawned.
    #[arg(long)]
    pub server: Option<String>,
    /// Spawned server: `[limits] queue_depth`.
    #[arg(long, default_value_t = 64)]
    pub queue_depth: usize,
    /// Spawned server: `[limits] max_batch`.
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Spawned server: `[limits] batch_wait_ms`.
    #[arg(long, default_value_t = 2)]
    pub batch_wait_ms: u64,
    /// The `vla-serve` binary to spawn (default: the one beside this `vla-bench`, as
    /// `cargo build --release -p vla-serve -p vla-bench` leaves them).
    #[arg(long)]
    pub server_bin: Option<std::path::PathBuf>,
    /// The whole run fails past this many seconds.
    #[arg(long, default_value_t = 1800)]
    pub timeout_s: u64,
}

/// A spawned `vla-serve serve`, killed on drop.
struct Spawned {
    child: Child,
    grpc: String,
    _config: TempConfig,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A config file removed on drop.
struct TempConfig(std::path::PathBuf);

impl Drop for TempConfig {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn spawn(a: &LoadArgs) -> anyhow::Result<Spawned> {
    let path = std::env::temp_dir().join(format!("vla-serve-bench-load-{}.toml", std::process::id()));
    let config = format!(
        "[limits]\nqueue_depth = {}\nmax_batch = {}\nbatch_wait_ms = {}\n\n[[models]]\nname = \"demo\"\nfamily = \"openvla-oft\"\ncheckpoint = \"{}\"\nnum_images = 2\n",
        a.queue_depth,
        a.max_batch,
        a.batch_wait_ms,
        vla_serve::config::DEMO_CHECKPOINT
    );
    std::fs::write(&path, config).with_context(|| format!("writing {}", path.display()))?;
    let config = TempConfig(path);
    let bin = match &a.server_bin {
        Some(b) => b.clone(),
        None => std::env::current_exe()?.with_file_name("vla-serve"),
    };
    anyhow::ensure!(bin.is_file(), "no server binary at {} (build it: cargo build --release -p vla-serve, or pass --server-bin)", bin.display());
    let mut child = Command::new(&bin)
        .args(["serve", "--rest-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--config"])
        .arg(&config.0)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting the demo server")?;
    let stdout = child.stdout.take().context("no stdout")?;
    let mut lines = BufReader::new(stdout).lines();
    let line = loop {
        match lines.next() {
            Some(l) if l.as_ref().is_ok_and(|l| l.starts_with("listening ")) => break l?,
            Some(_) => continue,
            None => anyhow::bail!("the demo server exited before listening"),
        }
    };
    let grpc = line.split_whitespace().find_map(|w| w.strip_prefix("grpc=")).context("no grpc= in the listening line")?;
    Ok(Spawned { child, grpc: format!("http://{grpc}"), _config: config })
}

/// The demo observation: two 224×224 PNG frames, 8 proprio values.
fn observation() -> anyhow::Result<pb::Observation> {
    let frame = |seed: u8| -> anyhow::Result<pb::Image> {
        let img = image::RgbImage::from_fn(224, 224, |x, y| image::Rgb([(x * 7 + y * 3) as u8 ^ seed, (x * 5) as u8 ^ seed, (y * 11 + seed as u32) as u8]));
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png)?;
        Ok(pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data: png.into_inner() })) })
    };
    Ok(pb::Observation {
        instruction: "pick up the black bowl".into(),
        images: vec![frame(1)?, frame(2)?],
        proprio: (0..8).map(|i| i as f32 * 0.1 - 0.3).collect(),
        ..Default::default()
    })
}

fn check_loopback(url: &str) -> anyhow::Result<()> {
    let host = url.split("://").nth(1).unwrap_or(url).split('/').next().unwrap_or("");
    let host = host.rsplit_once(':').map_or(host, |(h, _)| h).trim_matches(['[', ']']);
    let loopback = host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback());
    anyhow::ensure!(loopback, "--server {url}: the load test runs against loopback addresses only");
    Ok(())
}

/// One call's outcome: its status code name and latency.
type Outcome = (String, Duration);

async fn client(url: String, requests: usize, obs: pb::Observation) -> anyhow::Result<Vec<Outcome>> {
    let mut c = PolicyServiceClient::connect(url.clone()).await.with_context(|| format!("connecting to {url}"))?;
    let mut out = Vec::with_capacity(requests);
    for t in 0..requests {
        let mut o = obs.clone();
        o.timestep = t as u64;
        let start = Instant::now();
        let code = match c.predict(pb::PredictRequest { observation: Some(o) }).await {
            Ok(r) if r.get_ref().chunk.as_ref().is_some_and(|c| c.shape == [8, 7]) => "ok".to_string(),
            Ok(_) => "malformed".to_string(),
            Err(s) => format!("{:?}", s.code()),
        };
        out.push((code, start.elapsed()));
    }
    Ok(out)
}

fn percentile_ms(sorted: &[Duration], p: f64) -> Option<f64> {
    let i = ((sorted.len() as f64 * p).ceil() as usize).checked_sub(1)?;
    sorted.get(i.min(sorted.len() - 1)).map(|d| (d.as_secs_f64() * 1e4).round() / 10.0)
}

pub fn run(a: &LoadArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.clients > 0 && a.requests > 0, "--clients and --requests must be at least 1");
    let spawned = match &a.server {
        Some(url) => {
            check_loopback(url)?;
            None
        }
        None => Some(spawn(a)?),
    };
    let url = spawned.as_ref().map_or_else(|| a.server.clone().unwrap_or_default(), |s| s.grpc.clone());
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let obs = observation()?;
    let outcomes = runtime.block_on(async {
        wait_ready(&url).await?;
        let started = Instant::now();
        let tasks: Vec<_> = (0..a.clients).map(|_| tokio::spawn(client(url.clone(), a.requests, obs.clone()))).collect();
        let all = async {
            let mut all = Vec::new();
            for t in tasks {
                all.extend(t.await??);
            }
            anyhow::Ok(all)
        };
        let all =
            tokio::time::timeout(Duration::from_secs(a.timeout_s), all).await.map_err(|_| anyhow::anyhow!("the load test exceeded {} s", a.timeout_s))??;
        anyhow::Ok((all, started.elapsed()))
    })?;
    let (all, wall) = outcomes;
    let mut codes = std::collections::BTreeMap::<String, usize>::new();
    for (c, _) in &all {
        *codes.entry(c.clone()).or_default() += 1;
    }
    let mut ok: Vec<Duration> = all.iter().filter(|(c, _)| c == "ok").map(|(_, d)| *d).collect();
    let mut refused: Vec<Duration> = all.iter().filter(|(c, _)| c != "ok").map(|(_, d)| *d).collect();
    ok.sort();
    refused.sort();
    let report = json!({
        "clients": a.clients, "requests_per_client": a.requests, "total": all.len(),
        "codes": codes, "errors": refused.len(),
        "wall_s": (wall.as_secs_f64() * 100.0).round() / 100.0,
        "throughput_rps": ((ok.len() as f64 / wall.as_secs_f64()) * 10.0).round() / 10.0,
        "ok_ms": {"p50": percentile_ms(&ok, 0.50), "p99": percentile_ms(&ok, 0.99), "max": percentile_ms(&ok, 1.0)},
        "refused_ms": {"p50": percentile_ms(&refused, 0.50), "p99": percentile_ms(&refused, 0.99), "max": percentile_ms(&refused, 1.0)},
        "limits": {"queue_depth": a.queue_depth, "max_batch": a.max_batch, "batch_wait_ms": a.batch_wait_ms, "spawned": a.server.is_none()},
    });
    println!("{report}");
    Ok(())
}

/// Waits (bounded) until the server's gRPC health says SERVING.
async fn wait_ready(url: &str) -> anyhow::Result<()> {
    let until = Instant::now() + Duration::from_secs(120);
    while Instant::now() < until {
        if let Ok(mut c) = PolicyServiceClient::connect(url.to_string()).await {
            let ready = c.list_models(pb::ListModelsRequest {}).await.is_ok_and(|r| r.get_ref().models.iter().all(|m| m.state == pb::ModelState::Ready as i32));
            if ready {
                return Ok(());
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    anyhow::bail!("{url} was not ready within 120 s")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_servers_are_accepted() {
        for ok in ["http://127.0.0.1:50051", "127.0.0.1:1", "http://localhost:50051", "http://[::1]:50051"] {
            assert!(check_loopback(ok).is_ok(), "{ok}");
        }
        for bad in ["http://10.0.0.2:50051", "http://example.com:50051", "http://0.0.0.0:1"] {
            assert!(check_loopback(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn percentiles_pick_the_nearest_rank() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        assert_eq!((percentile_ms(&d, 0.5), percentile_ms(&d, 0.99), percentile_ms(&d, 1.0)), (Some(50.0), Some(99.0), Some(100.0)));
        assert_eq!(percentile_ms(&[], 0.5), None);
    }
}
