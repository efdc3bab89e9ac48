//! Shared harness: start the real `vla-serve` binary on free loopback ports, wait until it
//! is ready, and stop it (SIGTERM or kill) when the test ends.

#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine as _;
use serde_json::{json, Value};

pub mod pb {
    tonic::include_proto!("vla.v1");
}

pub const BIN: &str = env!("CARGO_BIN_EXE_vla-serve");
/// Every test gives up after this long rather than hang CI.
pub const TEST_TIMEOUT: Duration = Duration::from_secs(120);
const START_TIMEOUT: Duration = Duration::from_secs(60);
pub const DEMO_DIR: &str = "vla-serve/demo-openvla-oft-tiny-seed0";

pub struct Server {
    child: Child,
    pub rest: String,
    pub grpc: String,
    /// The openpi websocket endpoint (`http://` form), when the server runs one.
    pub openpi: Option<String>,
    pub log: Arc<Mutex<String>>,
    /// XDG_CACHE_HOME of this server (holds the synthesized demo checkpoint).
    pub cache: tempfile::TempDir,
    _config: Option<tempfile::NamedTempFile>,
}

/// Runs `fut` with the per-test time bound.
pub async fn bounded<T>(fut: impl std::future::Future<Output = T>) -> T {
    match tokio::time::timeout(TEST_TIMEOUT, fut).await {
        Ok(v) => v,
        Err(_) => panic!("test exceeded {TEST_TIMEOUT:?}"),
    }
}

fn pump(r: impl Read + Send + 'static, log: Arc<Mutex<String>>, first: Option<mpsc::Sender<String>>) {
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines().map_while(Result::ok) {
            if let (Some(tx), true) = (&first, line.starts_with("listening ")) {
                let _ = tx.send(line.clone());
            }
            let mut l = log.lock().unwrap();
            l.push_str(&line);
            l.push('\n');
        }
    });
}

fn addr(line: &str, key: &str) -> String {
    let v = line.split_whitespace().find_map(|w| w.strip_prefix(&format!("{key}="))).unwrap_or_else(|| panic!("no {key}= in `{line}`"));
    format!("http://{v}")
}

impl Server {
    /// The demo server (no config).
    pub fn demo() -> Self {
        Self::spawn(None, &[])
    }

    /// A server from TOML text; addresses are overridden to free loopback ports.
    pub fn with_config(toml: &str) -> Self {
        Self::with_config_args(toml, &[])
    }

    /// The demo model with the given `[limits]` / `[server]` extras.
    pub fn demo_with(extra: &str) -> Self {
        Self::with_config(&format!("{extra}\n{DEMO_MODEL}"))
    }

    /// A server from TOML text with extra `serve` flags.
    pub fn with_config_args(toml: &str, args: &[&str]) -> Self {
        let mut f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
        std::io::Write::write_all(&mut f, toml.as_bytes()).unwrap();
        Self::spawn(Some(f), args)
    }

    fn spawn(config: Option<tempfile::NamedTempFile>, extra: &[&str]) -> Self {
        let cache = tempfile::tempdir().unwrap();
        let mut cmd = Command::new(BIN);
        cmd.args(["serve", "--rest-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"]).args(extra);
        if let Some(f) = &config {
            cmd.arg("--config").arg(f.path());
        }
        cmd.env("XDG_CACHE_HOME", cache.path()).env("RUST_LOG", "info").env_remove("VLA_SERVE_CONFIG");
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).stdin(Stdio::null());
        let mut child = cmd.spawn().expect("start vla-serve");
        let log = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = mpsc::channel();
        pump(child.stdout.take().unwrap(), log.clone(), Some(tx));
        pump(child.stderr.take().unwrap(), log.clone(), None);
        let line = match rx.recv_timeout(START_TIMEOUT) {
            Ok(l) => l,
            Err(_) => {
                let _ = child.kill();
                panic!("server printed no `listening` line; log:\n{}", log.lock().unwrap());
            }
        };
        let openpi = line.contains(" openpi=").then(|| addr(&line, "openpi"));
        Server { rest: addr(&line, "rest"), grpc: addr(&line, "grpc"), openpi, child, log, cache, _config: config }
    }

    pub fn demo_checkpoint(&self) -> PathBuf {
        self.cache.path().join(DEMO_DIR)
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Polls `/readyz` until it answers 200.
    pub async fn ready(self) -> Self {
        let client = reqwest::Client::new();
        let start = Instant::now();
        while start.elapsed() < START_TIMEOUT {
            if let Ok(r) = client.get(format!("{}/readyz", self.rest)).send().await {
                if r.status() == 200 {
                    return self;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("server never became ready; log:\n{}", self.log());
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends SIGTERM and waits (bounded) for the exit status.
    pub fn terminate(&mut self) -> ExitStatus {
        let ok = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(ok.success());
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "no exit 30 s after SIGTERM; log:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub const DEMO_MODEL: &str = r#"
[[models]]
name = "demo"
family = "openvla-oft"
checkpoint = "builtin:demo"
dtype = "f32"
num_images = 2
"#;

/// A deterministic RGB test picture as PNG bytes.
pub fn png(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7 + y * 3) as u8 ^ seed, (x * 5) as u8 ^ seed, (y * 11 + seed as u32) as u8]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// The same picture's raw RGB bytes.
pub fn raw(w: u32, h: u32, seed: u8) -> Vec<u8> {
    image::load_from_memory(&png(w, h, seed)).unwrap().to_rgb8().into_raw()
}

pub fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

pub const INSTRUCTION: &str = "pick up the black bowl";

pub fn proprio(shift: f32) -> Vec<f32> {
    (0..8).map(|i| (i as f32 * 0.1 - 0.3 + shift).clamp(-1.0, 1.0)).collect()
}

/// A valid `/v1/predict` body for the demo model.
pub fn predict_body() -> Value {
    json!({
        "instruction": INSTRUCTION,
        "images": [{"png": b64(&png(224, 224, 1))}, {"png": b64(&png(224, 224, 2))}],
        "proprio": proprio(0.0),
        "trace": true,
    })
}

pub async fn post(client: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(url).json(body).send().await.expect("request");
    let status = r.status().as_u16();
    let text = r.text().await.expect("body");
    (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
}

/// The actions of a `/v1/predict` answer as exact f64 bits.
pub fn action_bits(v: &Value) -> Vec<u64> {
    v["actions"].as_array().expect("actions").iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap().to_bits())).collect()
}

pub fn injected_layers(v: &Value) -> Vec<u64> {
    v["trace"]["layers"].as_array().expect("trace").iter().filter(|l| l["injected"] == true).map(|l| l["layer"].as_u64().unwrap()).collect()
}

/// A gRPC observation equal to [`predict_body`].
pub fn observation(timestep: u64) -> pb::Observation {
    let img = |seed| pb::Image { data: Some(pb::image::Data::Encoded(pb::EncodedImage { format: pb::ImageFormat::Png as i32, data: png(224, 224, seed) })) };
    pb::Observation { instruction: INSTRUCTION.into(), images: vec![img(1), img(2)], proprio: proprio(0.0), trace: true, timestep, ..Default::default() }
}

pub async fn grpc_client(s: &Server) -> pb::policy_service_client::PolicyServiceClient<tonic::transport::Channel> {
    pb::policy_service_client::PolicyServiceClient::connect(s.grpc.clone()).await.expect("connect gRPC")
}

pub fn repo_root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// Polls `/metrics` (bounded) until `line` shows; the engine thread records after it answers.
pub async fn wait_for_metric(s: &Server, line: &str) -> String {
    let mut text = String::new();
    for _ in 0..100 {
        text = reqwest::get(format!("{}/metrics", s.rest)).await.unwrap().text().await.unwrap();
        if text.contains(line) {
            return text;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("metric `{line}` never appeared in:\n{text}");
}

/// Whether an optional dependency runs (a skip then goes through `vla_testkit::skip`).
#[allow(unused_imports)]
pub use vla_testkit::runs as have;

/// Largest absolute difference between two `[[f64]]` JSON matrices, over `b`'s largest
/// magnitude (the parity tests' relative error).
pub fn max_rel(a: &Value, b: &Value) -> f64 {
    let flat = |v: &Value| -> Vec<f64> { v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect() };
    let (a, b) = (flat(a), flat(b));
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    a.iter().zip(&b).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// A committed reference fixture folder, e.g. `fixture_dir("cogact")`.
pub fn fixture_dir(family: &str) -> PathBuf {
    repo_root().join("tests/fixtures").join(family)
}

/// `tests/fixtures/<family>/expected.json`.
pub fn fixture_expected(family: &str) -> Value {
    let path = fixture_dir(family).join("expected.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}
