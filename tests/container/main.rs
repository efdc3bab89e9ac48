//! The container end to end (#23): the images `docker/image.sh` builds from this test's own
//! `vla-serve` binary (no registry: the base comes from `docker/base.sh`), run the way
//! docker/README.md says, then checked from the host. Skipped with a notice when `docker info`
//! fails. Ports are published on 127.0.0.1 only; containers sit on networks this test creates
//! (the two-host link is `--internal`); a guard removes containers, networks and temp dirs,
//! also on failure. The scenarios share one lock: they run one at a time.
//!
//! `k8s.rs` checks deploy/k8s.yaml and needs no Docker.

#[path = "../e2e/common/mod.rs"]
mod common;
mod k8s;

use std::io::Read;
use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::*;
use serde_json::Value;
use tokio_stream::StreamExt;

const SERVER_IMAGE: &str = "vla-serve:local";
const ROBOT_IMAGE: &str = "vla-robot:local";
/// One scenario's bound, images aside (they are built once, under their own bound).
const SCENARIO_TIMEOUT: Duration = Duration::from_secs(240);
const READY_TIMEOUT: Duration = Duration::from_secs(60);

// ---------------------------------------------------------------------------------------------
// Commands, bounded.

struct Out {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

impl Out {
    fn ok(&self) -> bool {
        self.code == Some(0)
    }
    fn text(&self) -> String {
        format!("{}{}", self.stdout, self.stderr)
    }
}

/// Runs a command to its end or `limit` (then kills it: code None).
fn run(program: &str, args: &[&str], limit: Duration) -> Out {
    run_env(program, args, &[], limit)
}

fn run_env(program: &str, args: &[&str], env: &[(&str, String)], limit: Duration) -> Out {
    let mut cmd = Command::new(program);
    cmd.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => return Out { code: None, stdout: String::new(), stderr: format!("{program}: {e}") },
    };
    let pipe = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let out = pipe(Box::new(child.stdout.take().unwrap()));
    let err = pipe(Box::new(child.stderr.take().unwrap()));
    let start = Instant::now();
    let code = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status.code(),
            Ok(None) if start.elapsed() < limit => std::thread::sleep(Duration::from_millis(20)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
        }
    };
    let mut stderr = err.join().unwrap_or_default();
    if code.is_none() {
        stderr.push_str(&format!("\n(killed after {limit:?})"));
    }
    Out { code, stdout: out.join().unwrap_or_default(), stderr }
}

fn docker(args: &[&str]) -> Out {
    run("docker", args, Duration::from_secs(60))
}

/// `docker ARGS`, which must succeed.
fn docker_ok(args: &[&str]) -> String {
    let o = docker(args);
    assert!(o.ok(), "docker {} failed: {}", args.join(" "), o.text());
    o.stdout.trim().to_string()
}

fn inspect(name: &str, format: &str) -> String {
    docker(&["inspect", "-f", format, name]).stdout.trim().to_string()
}

fn logs(name: &str) -> String {
    docker(&["logs", name]).text()
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn now_s() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_secs_f64()
}

async fn within<T>(limit: Duration, fut: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(limit, fut).await.unwrap_or_else(|_| panic!("scenario exceeded {limit:?}"))
}

// ---------------------------------------------------------------------------------------------
// Docker present, the images built once, one scenario at a time.

/// An async lock: a scenario holds it across its awaits (a std guard there is what clippy forbids).
static LOCK: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
static DOCKER: OnceLock<Result<(), String>> = OnceLock::new();
static IMAGES: OnceLock<Result<(), String>> = OnceLock::new();

/// The lock and built images, or None (a printed, recorded skip) when Docker is absent.
async fn docker_or_skip() -> Option<tokio::sync::MutexGuard<'static, ()>> {
    let guard = LOCK.lock().await;
    let present = DOCKER.get_or_init(|| {
        let o = run("docker", &["info", "--format", "{{.ServerVersion}}"], Duration::from_secs(30));
        if o.ok() {
            Ok(())
        } else {
            Err(o.text().lines().find(|l| !l.trim().is_empty()).unwrap_or("no output").trim().to_string())
        }
    });
    if let Err(why) = present {
        vla_testkit::skip("container e2e", &format!("docker info failed: {why}"), vla_testkit::Missing::Environment);
        return None;
    }
    if let Err(e) = IMAGES.get_or_init(build_images) {
        panic!("{e}");
    }
    Some(guard)
}

/// `docker/image.sh server BIN` (base.sh first: cached by tag) and `docker/image.sh robot`.
fn build_images() -> Result<(), String> {
    let script = repo_root().join("docker/image.sh");
    let script = script.to_str().unwrap();
    for (what, args, limit) in [("server", vec!["server", BIN], 1200), ("robot", vec!["robot"], 600)] {
        let t0 = Instant::now();
        let o = run(script, &args, Duration::from_secs(limit));
        if !o.ok() {
            return Err(format!("docker/image.sh {} failed:\n{}", args.join(" "), o.text()));
        }
        println!("container e2e: {what} image in {:.1} s\n{}", t0.elapsed().as_secs_f64(), o.stderr.trim());
    }
    Ok(())
}

/// Containers, networks and files of one scenario, removed on drop (also when it panics).
struct Scene {
    prefix: String,
    containers: Vec<String>,
    networks: Vec<String>,
    /// A compose project brought up: (compose command, project, file).
    compose: Option<(Vec<String>, String, String)>,
    dir: tempfile::TempDir,
}

impl Scene {
    fn new(name: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        // The container user (uid 10001) reads the mounted files: the tree must be traversable.
        chmod(dir.path(), 0o755);
        Scene { prefix: format!("vla-e2e-{}-{name}", std::process::id()), containers: vec![], networks: vec![], compose: None, dir }
    }

    fn container(&mut self, role: &str) -> String {
        let name = format!("{}-{role}", self.prefix);
        self.containers.push(name.clone());
        name
    }

    /// A bridge for the published ports; no masquerading, so nothing leaves through it.
    fn public_network(&mut self) -> String {
        let name = format!("{}-pub", self.prefix);
        docker_ok(&["network", "create", "-o", "com.docker.network.bridge.enable_ip_masquerade=false", &name]);
        self.networks.push(name.clone());
        name
    }

    /// An `--internal` network with a subnet of its own (so a container can rejoin at its address).
    fn internal_network(&mut self) -> (String, String) {
        let name = format!("{}-link", self.prefix);
        let mut last = String::new();
        for third in 200..232 {
            let subnet = format!("172.31.{third}.0/24");
            let o = docker(&["network", "create", "--internal", "--subnet", &subnet, &name]);
            if o.ok() {
                self.networks.push(name.clone());
                return (name, format!("172.31.{third}"));
            }
            last = o.text();
        }
        panic!("no free subnet for an internal network: {last}");
    }

    fn write(&self, rel: &str, text: &str) -> std::path::PathBuf {
        let p = self.dir.path().join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        chmod(p.parent().unwrap(), 0o755);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for Scene {
    fn drop(&mut self) {
        if let Some((cmd, project, file)) = &self.compose {
            let mut args: Vec<&str> = cmd[1..].iter().map(String::as_str).collect();
            args.extend_from_slice(&["-p", project, "-f", file, "down", "-v", "--remove-orphans", "-t", "5"]);
            let _ = run(&cmd[0], &args, Duration::from_secs(90));
        }
        for c in &self.containers {
            let _ = docker(&["rm", "-f", "-v", c]);
        }
        for n in &self.networks {
            let _ = docker(&["network", "rm", n]);
        }
    }
}

fn chmod(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
}

/// A server container, as docker/README.md runs it.
struct Served {
    name: String,
    rest: String,
    grpc: String,
    started: Instant,
}

const RUN_FLAGS: &[&str] = &["--cpus", "2", "--memory", "4g", "--read-only", "--tmpfs", "/tmp:rw,size=64m,mode=1777", "-e", "XDG_CACHE_HOME=/tmp/cache"];

fn start_server(scene: &mut Scene, role: &str, network: &str, extra: &[&str]) -> Served {
    let name = scene.container(role);
    let (rest, grpc) = (free_port(), free_port());
    let (p_rest, p_grpc) = (format!("127.0.0.1:{rest}:8000"), format!("127.0.0.1:{grpc}:50051"));
    let mut args = vec!["run", "-d", "--name", &name, "--network", network, "-p", &p_rest, "-p", &p_grpc];
    args.extend_from_slice(RUN_FLAGS);
    args.extend_from_slice(extra);
    args.push(SERVER_IMAGE);
    let started = Instant::now();
    docker_ok(&args);
    Served { name, rest: format!("http://127.0.0.1:{rest}"), grpc: format!("http://127.0.0.1:{grpc}"), started }
}

/// Seconds from `docker run` to the first 200 from /readyz on the published port.
async fn ready(s: &Served) -> f64 {
    let http = reqwest::Client::builder().timeout(Duration::from_secs(2)).build().unwrap();
    let mut polls = 0u32;
    while s.started.elapsed() < READY_TIMEOUT {
        if let Ok(r) = http.get(format!("{}/readyz", s.rest)).send().await {
            if r.status() == 200 {
                return s.started.elapsed().as_secs_f64();
            }
        }
        polls += 1;
        if polls.is_multiple_of(20) && inspect(&s.name, "{{.State.Running}}") != "true" {
            panic!("{} exited before ready ({}):\n{}", s.name, inspect(&s.name, "{{.State.ExitCode}}"), logs(&s.name));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{} not ready after {READY_TIMEOUT:?}:\n{}", s.name, logs(&s.name));
}

/// The official-layout tiny OFT checkpoint and a config serving it from /models/oft.
fn checkpoint_and_config(scene: &Scene) -> (String, String) {
    let models = scene.dir.path().join("models");
    let out = Command::new(BIN).args(["synth", "openvla-oft", "--size", "tiny", "--out"]).arg(models.join("oft")).output().unwrap();
    assert!(out.status.success(), "synth: {}", String::from_utf8_lossy(&out.stderr));
    // `synth` writes the safetensors files 0600: make the tree readable by uid 10001.
    chmod(&models, 0o755);
    chmod(&models.join("oft"), 0o755);
    for f in std::fs::read_dir(models.join("oft")).unwrap() {
        chmod(&f.unwrap().path(), 0o644);
    }
    let config = scene.write(
        "config/vla-serve.toml",
        "[server]\nrest_addr = \"0.0.0.0:8000\"\ngrpc_addr = \"0.0.0.0:50051\"\n\n[[models]]\nname = \"oft\"\nfamily = \"openvla-oft\"\ncheckpoint = \"/models/oft\"\ndtype = \"f32\"\nnum_images = 2\n",
    );
    (models.to_str().unwrap().to_string(), config.parent().unwrap().to_str().unwrap().to_string())
}

fn image_mb(image: &str) -> f64 {
    inspect(image, "{{.Size}}").parse::<f64>().unwrap_or(0.0) / 1e6
}

fn is_chunk(v: &Value) -> bool {
    v["shape"] == serde_json::json!([8, 7])
        && v["actions"].as_array().is_some_and(|rows| {
            rows.len() == 8 && rows.iter().all(|r| r.as_array().is_some_and(|r| r.len() == 7 && r.iter().all(|x| x.as_f64().is_some_and(f64::is_finite))))
        })
}

// ---------------------------------------------------------------------------------------------
// 1. The image serves from the host, as uid 10001, and turns healthy.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_image_serves_rest_and_grpc_from_the_host_as_uid_10001_and_turns_healthy() {
    let Some(_lock) = docker_or_skip().await else { return };
    within(SCENARIO_TIMEOUT, async {
        let mut scene = Scene::new("serve");
        let net = scene.public_network();

        // No shell in the image, and it says it runs as 10001.
        let sh = docker(&["run", "--rm", "--network", "none", "--entrypoint", "/bin/sh", SERVER_IMAGE, "-c", "true"]);
        assert!(!sh.ok() && sh.text().contains("no such file"), "the image has a shell: {}", sh.text());
        assert_eq!(inspect(SERVER_IMAGE, "{{.Config.User}}"), "10001:10001");

        // The demo: seconds to /readyz.
        let demo = start_server(&mut scene, "demo", &net, &[]);
        let demo_s = ready(&demo).await;
        docker_ok(&["rm", "-f", "-v", &demo.name]);

        // A synthesized checkpoint mounted read-only at /models, its config at /config.
        let (models, config) = checkpoint_and_config(&scene);
        let (m, c) = (format!("{models}:/models:ro"), format!("{config}:/config:ro"));
        let s = start_server(&mut scene, "ckpt", &net, &["-v", &m, "-v", &c, "-e", "VLA_SERVE_CONFIG=/config/vla-serve.toml"]);
        let ckpt_s = ready(&s).await;

        // REST /v1/predict.
        let (status, body) = post(&reqwest::Client::new(), &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200, "{body}");
        assert!(is_chunk(&body) && body["model"] == "oft", "{body}");

        // gRPC health, then Predict.
        let channel = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.expect("connect gRPC");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        // gRPC health follows readiness on a 100 ms poll, so it may trail /readyz briefly.
        let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
        for service in ["", "vla.v1.PolicyService"] {
            let mut status = 0;
            for _ in 0..50 {
                status = health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner().status;
                if status == serving {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            assert_eq!(status, serving, "health of {service:?}");
        }
        let mut g = pb::policy_service_client::PolicyServiceClient::new(channel);
        let chunk = g.predict(pb::PredictRequest { observation: Some(observation(7)) }).await.unwrap().into_inner().chunk.unwrap();
        assert_eq!((chunk.shape.as_slice(), chunk.model.as_str(), chunk.timestep), (&[8, 7][..], "oft", 7));

        // The process runs as uid/gid 10001 (read from the kernel, not from the image's config).
        let pid = inspect(&s.name, "{{.State.Pid}}");
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
        for key in ["Uid:", "Gid:"] {
            let ids: Vec<&str> = status.lines().find(|l| l.starts_with(key)).unwrap().split_whitespace().skip(1).collect();
            assert!(ids.iter().all(|id| *id == "10001"), "{key} {ids:?}");
        }

        // The HEALTHCHECK (interval 5 s) turns healthy.
        let t0 = Instant::now();
        let mut health_status = String::new();
        while t0.elapsed() < Duration::from_secs(40) {
            health_status = inspect(&s.name, "{{.State.Health.Status}}");
            if health_status == "healthy" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        assert_eq!(health_status, "healthy", "{}", inspect(&s.name, "{{json .State.Health}}"));
        let healthy_s = s.started.elapsed().as_secs_f64();

        println!(
            "container figures: image {SERVER_IMAGE} {:.0} MB; /readyz after `docker run`: demo {demo_s:.2} s, mounted checkpoint {ckpt_s:.2} s; healthy after {healthy_s:.1} s",
            image_mb(SERVER_IMAGE)
        );
    })
    .await
}

// ---------------------------------------------------------------------------------------------
// 2. `docker stop` during load drains in-flight requests and exits 0 within the grace period.

enum Outcome {
    /// A status and a complete body.
    Answer { status: u16, body: String, start: Instant, end: Instant },
    /// No answer at all (connection refused or closed before a status line): a refusal.
    Refused(String),
    /// A status line, then a body that broke off.
    Broken { status: u16, error: String },
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn docker_stop_during_load_drains_in_flight_requests_and_exits_0() {
    let Some(_lock) = docker_or_skip().await else { return };
    within(SCENARIO_TIMEOUT, async {
        let mut scene = Scene::new("stop");
        let net = scene.public_network();
        let s = start_server(&mut scene, "server", &net, &[]);
        ready(&s).await;

        let stopping = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let url = format!("{}/v1/predict", s.rest);
        let mut clients = Vec::new();
        for _ in 0..4 {
            let (url, stopping) = (url.clone(), stopping.clone());
            clients.push(tokio::spawn(async move {
                let http = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
                let body = predict_body();
                let mut seen = Vec::new();
                let mut after_stop = 0;
                for _ in 0..400 {
                    if stopping.load(std::sync::atomic::Ordering::SeqCst) {
                        after_stop += 1;
                        if after_stop > 20 {
                            break;
                        }
                    }
                    let start = Instant::now();
                    match http.post(&url).json(&body).send().await {
                        Err(e) => {
                            seen.push(Outcome::Refused(e.to_string()));
                            tokio::time::sleep(Duration::from_millis(50)).await;
                        }
                        Ok(r) => {
                            let status = r.status().as_u16();
                            match r.text().await {
                                Ok(body) => seen.push(Outcome::Answer { status, body, start, end: Instant::now() }),
                                Err(e) => seen.push(Outcome::Broken { status, error: e.to_string() }),
                            }
                        }
                    }
                }
                seen
            }));
        }
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let signal = Instant::now();
        stopping.store(true, std::sync::atomic::Ordering::SeqCst);
        let name = s.name.clone();
        let stop = tokio::task::spawn_blocking(move || run("docker", &["stop", "-t", "20", &name], Duration::from_secs(40))).await.unwrap();
        let stop_s = signal.elapsed().as_secs_f64();
        assert!(stop.ok(), "docker stop: {}", stop.text());

        let mut all = Vec::new();
        for c in clients {
            all.extend(within(Duration::from_secs(60), c).await.unwrap());
        }
        let (mut ok, mut in_flight, mut refused, mut other) = (0, 0, 0, 0);
        let mut refusals = std::collections::BTreeSet::new();
        for o in &all {
            match o {
                Outcome::Answer { status: 200, body, start, end } => {
                    let v: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("a 200 with a broken body ({e}): {body:.200}"));
                    assert!(is_chunk(&v), "a 200 that is not an 8x7 chunk: {body:.300}");
                    ok += 1;
                    if *start < signal && *end > signal {
                        in_flight += 1;
                    }
                }
                Outcome::Answer { status, body, .. } => {
                    // A refusal while draining: a JSON error, never a half answer.
                    let v: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("a {status} with a broken body ({e}): {body:.200}"));
                    assert!(v["error"]["code"].is_string(), "a {status} without an error object: {body:.200}");
                    other += 1;
                }
                Outcome::Refused(e) => {
                    refused += 1;
                    refusals.insert(e.clone());
                }
                Outcome::Broken { status, error } => panic!("a {status} answer broke off mid-body: {error}"),
            }
        }
        let code = inspect(&s.name, "{{.State.ExitCode}}");
        let log = logs(&s.name);
        println!("container stop under load: {ok} answered 200 ({in_flight} in flight at SIGTERM), {other} refused with an error body, {refused} not connected {refusals:?}; `docker stop` took {stop_s:.2} s, exit {code}");
        assert_eq!(code, "0", "exit code after docker stop; log:\n{log}");
        assert_eq!(inspect(&s.name, "{{.State.OOMKilled}}"), "false");
        assert!(stop_s < 20.0, "not stopped within the 20 s grace period ({stop_s:.1} s): SIGKILL'd");
        assert!(in_flight >= 1, "no request was in flight at SIGTERM (ok {ok}); cannot tell whether it drains");
        assert!(log.contains("drained; exiting"), "no drain in the log:\n{log}");
    })
    .await
}

// ---------------------------------------------------------------------------------------------
// 3. A bad config or a missing checkpoint: the container exits non-zero naming the problem.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_config_or_a_missing_checkpoint_exits_non_zero_naming_the_problem() {
    let Some(_lock) = docker_or_skip().await else { return };
    within(SCENARIO_TIMEOUT, async {
        let mut scene = Scene::new("bad");
        scene.write("config/bad-family.toml", "[[models]]\nname = \"oft\"\nfamily = \"no-such-family\"\ncheckpoint = \"/models/oft\"\n");
        scene.write("config/bad-toml.toml", "[server\nrest_addr = \"0.0.0.0:8000\"\n");
        scene.write("config/missing.toml", "[[models]]\nname = \"oft\"\nfamily = \"openvla-oft\"\ncheckpoint = \"/models/absent\"\nnum_images = 2\n");
        std::fs::create_dir_all(scene.dir.path().join("models")).unwrap();
        chmod(&scene.dir.path().join("models"), 0o755);
        let root = scene.dir.path().to_str().unwrap().to_string();
        let (m, c) = (format!("{root}/models:/models:ro"), format!("{root}/config:/config:ro"));
        for (file, wants) in [
            ("bad-family.toml", &["/config/bad-family.toml", "models[0].family", "unknown variant `no-such-family`"][..]),
            ("bad-toml.toml", &["/config/bad-toml.toml", "TOML parse error at line 1"][..]),
            ("missing.toml", &["no model could be loaded", "model `oft`", "/models/absent", "No such file or directory"][..]),
        ] {
            let name = scene.container(file.trim_end_matches(".toml"));
            let env = format!("VLA_SERVE_CONFIG=/config/{file}");
            let mut args = vec!["run", "--name", &name, "--network", "none"];
            args.extend_from_slice(RUN_FLAGS);
            args.extend_from_slice(&["-v", &m, "-v", &c, "-e", &env, SERVER_IMAGE]);
            let t0 = Instant::now();
            let o = run("docker", &args, Duration::from_secs(60));
            let code = inspect(&name, "{{.State.ExitCode}}");
            let text = o.text();
            println!(
                "container with {file}: exit {code} after {:.2} s: {}",
                t0.elapsed().as_secs_f64(),
                text.lines().filter(|l| l.contains("error")).collect::<Vec<_>>().join(" | ")
            );
            assert!(o.code.is_some() && code != "0" && !code.is_empty(), "{file}: exit {code}\n{text}");
            for w in wants {
                assert!(text.contains(w), "{file}: the output does not name `{w}`:\n{text}");
            }
        }
    })
    .await
}

// ---------------------------------------------------------------------------------------------
// 4. The workstation as two hosts: a robot container's control loop over gRPC Session, the
//    link cut for a few seconds mid-stream and restored.

const HZ: f64 = 10.0;
const STEPS: u32 = 160;
const DEADLINE_MS: f64 = 500.0;
const CUT: Duration = Duration::from_secs(4);

/// The server's established gRPC connections from `peer_ip` (local ports, from its network
/// namespace), or None when nsenter cannot enter it (not root).
fn server_conns(server_pid: &str, peer_ip: &str) -> Option<Vec<String>> {
    let o = run("nsenter", &["-t", server_pid, "-n", "ss", "-tnH", "state", "established"], Duration::from_secs(10));
    if !o.ok() {
        return None;
    }
    Some(
        o.stdout
            .lines()
            .filter_map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                (f.len() >= 4 && f[2].ends_with(":50051") && f[3].starts_with(&format!("{peer_ip}:"))).then(|| f[3].to_string())
            })
            .collect(),
    )
}

fn robot_events(name: &str) -> Vec<Value> {
    docker(&["logs", name]).stdout.lines().filter_map(|l| serde_json::from_str::<Value>(l).ok()).collect()
}

fn metric(text: &str, line_prefix: &str) -> u64 {
    text.lines().find(|l| l.starts_with(line_prefix)).and_then(|l| l.rsplit(' ').next()?.parse().ok()).unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_robot_survives_a_cut_link_without_executing_a_timestep_twice() {
    let Some(_lock) = docker_or_skip().await else { return };
    within(SCENARIO_TIMEOUT, async {
        let mut scene = Scene::new("robot");
        let public = scene.public_network();
        let (link, net_prefix) = scene.internal_network();
        let robot_ip = format!("{net_prefix}.50");

        let s = start_server(&mut scene, "server", &public, &[]);
        docker_ok(&["network", "connect", "--alias", "vla-server", &link, &s.name]);
        ready(&s).await;
        let robot = scene.container("robot");
        let (hz, steps, deadline) = (HZ.to_string(), STEPS.to_string(), DEADLINE_MS.to_string());
        docker_ok(&[
            "run", "-d", "--name", &robot, "--network", &link, "--ip", &robot_ip, "--read-only", "--tmpfs", "/tmp:rw,size=64m,mode=1777", ROBOT_IMAGE,
            "--server", "vla-server:50051", "--hz", &hz, "--steps", &steps, "--deadline-ms", &deadline,
        ]);

        // Let the loop run a while.
        let t0 = Instant::now();
        while robot_events(&robot).iter().filter(|e| e["event"] == "exec").count() < 25 {
            assert!(t0.elapsed() < Duration::from_secs(60), "the robot executed too little in 60 s:\n{}", logs(&robot));
            assert_eq!(inspect(&robot, "{{.State.Running}}"), "true", "the robot stopped:\n{}", logs(&robot));
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let server_pid = inspect(&s.name, "{{.State.Pid}}");
        let before_cut = server_conns(&server_pid, &robot_ip);

        // The other client: the host's own Session (published port) at 5 Hz across the cut.
        let grpc = s.grpc.clone();
        let other = tokio::spawn(async move {
            let mut g = pb::policy_service_client::PolicyServiceClient::connect(grpc).await.expect("connect gRPC");
            let (tx, rx) = tokio::sync::mpsc::channel(1);
            let mut answers = g.session(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
            let mut seen = Vec::new();
            for t in 0..40u64 {
                let sent = Instant::now();
                tx.send(observation(t)).await.unwrap();
                let c = tokio::time::timeout(Duration::from_secs(3), answers.next()).await;
                let c = c.unwrap_or_else(|_| panic!("the other client's frame {t} got no answer in 3 s")).expect("stream open").expect("chunk");
                seen.push((c.timestep, sent.elapsed()));
                tokio::time::sleep(Duration::from_millis(200).saturating_sub(sent.elapsed())).await;
            }
            seen
        });

        // Cut the robot's link mid-stream, then restore it at the same address.
        tokio::time::sleep(Duration::from_millis(500)).await;
        docker_ok(&["network", "disconnect", &link, &robot]);
        let cut_at = now_s();
        tokio::time::sleep(CUT).await;
        let restore_at = now_s();
        docker_ok(&["network", "connect", "--ip", &robot_ip, &link, &robot]);
        let restored_at = now_s();

        // The server lets go of the abandoned connection.
        let mut freed_after = None;
        if let Some(old) = &before_cut {
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(30) {
                let now = server_conns(&server_pid, &robot_ip).unwrap_or_default();
                if !old.iter().any(|c| now.contains(c)) {
                    freed_after = Some(now_s() - restored_at);
                    break;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        } else {
            vla_testkit::skip("container e2e: the server's sockets after the cut", "nsenter into the server's network namespace failed (needs root)", vla_testkit::Missing::Environment);
        }

        let other_seen = within(Duration::from_secs(60), other).await.unwrap();
        let t0 = Instant::now();
        while inspect(&robot, "{{.State.Running}}") == "true" {
            assert!(t0.elapsed() < Duration::from_secs(STEPS as u64 / HZ as u64 + 30), "the robot did not finish:\n{}", logs(&robot));
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        assert_eq!(inspect(&robot, "{{.State.ExitCode}}"), "0", "robot:\n{}", logs(&robot));
        let metrics = reqwest::get(format!("{}/metrics", s.rest)).await.unwrap().text().await.unwrap();

        // What the robot saw, into the test log (and a file beside the test's target dir).
        let events = robot_events(&robot);
        let raw = docker(&["logs", &robot]).stdout;
        let saved = Path::new(env!("CARGO_TARGET_TMPDIR")).join("container-e2e-robot.jsonl");
        let _ = std::fs::write(&saved, &raw);
        let rel = |e: &Value| e["wall"].as_f64().unwrap_or(0.0) - cut_at;
        println!("robot log ({} events, saved to {}); times relative to the cut; the link was down {:.2} s .. {:.2} s:", events.len(), saved.display(), 0.0, restore_at - cut_at);
        for e in &events {
            if e["event"] != "exec" || rel(e).abs() < 1.5 || (rel(e) - (restored_at - cut_at)).abs() < 3.0 {
                println!("  {:+7.3} s {e}", rel(e));
            }
        }

        let execs: Vec<&Value> = events.iter().filter(|e| e["event"] == "exec").collect();
        let holds: Vec<&Value> = events.iter().filter(|e| e["event"] == "hold").collect();
        let ts: Vec<u64> = execs.iter().map(|e| e["t"].as_u64().unwrap()).collect();
        // No timestep executed twice, in order, and each executed chunk is the one asked for.
        assert!(ts.windows(2).all(|w| w[0] < w[1]), "executed timesteps not strictly increasing: {ts:?}");
        assert!(execs.iter().all(|e| e["chunk_t"] == e["t"]), "a chunk executed at another timestep");
        let done = events.iter().find(|e| e["event"] == "done").expect("the robot's done line");
        assert_eq!(done["duplicates"], 0);
        // Held timesteps are never executed.
        let held: Vec<u64> = holds.iter().map(|e| e["t"].as_u64().unwrap()).collect();
        assert!(held.iter().all(|t| !ts.contains(t)), "a held timestep was executed later: {held:?}");
        assert_eq!(ts.len() + held.len(), STEPS as usize, "every tick either executed or held");

        // It noticed within its deadline (plus one tick) and executed nothing while cut off.
        let first_hold = holds.iter().map(|e| rel(e)).find(|r| *r > -0.2).expect("no hold after the cut");
        let period = 1.0 / HZ;
        assert!(first_hold <= DEADLINE_MS / 1000.0 + period + 0.3, "first hold {first_hold:.2} s after the cut");
        let during: Vec<&&Value> = execs.iter().filter(|e| rel(e) > 0.05 && rel(e) < restore_at - cut_at).collect();
        assert!(during.is_empty(), "executed while the link was down: {during:?}");
        // It reconnected (a new link) and resumed.
        let pre_link = execs.iter().filter(|e| rel(e) < 0.0).map(|e| e["link"].as_u64().unwrap()).max().unwrap();
        let after: Vec<&&Value> = execs.iter().filter(|e| rel(e) > restore_at - cut_at).collect();
        assert!(after.len() >= 20, "only {} actions after the link came back", after.len());
        assert!(after.iter().all(|e| e["link"].as_u64().unwrap() > pre_link), "resumed on the abandoned stream");
        let resumed = after.first().map(|e| rel(e) - (restore_at - cut_at)).unwrap();
        let spurious: Vec<&&Value> = holds.iter().filter(|e| rel(e) < -0.2 || rel(e) > restored_at - cut_at + 5.0).collect();
        assert!(spurious.len() <= 2, "holds far from the cut: {spurious:?}");

        // The other client was served throughout, in order.
        assert_eq!(other_seen.iter().map(|s| s.0).collect::<Vec<_>>(), (0..40).collect::<Vec<_>>());
        let slowest = other_seen.iter().map(|s| s.1).max().unwrap();

        // The server did at most the abandoned stream's one in-flight frame, and let its
        // connection go once the robot's side could answer again.
        let session_ok = metric(&metrics, "vla_requests_total{model=\"demo\",api=\"grpc_session\",code=\"ok\"}");
        let unexecuted = session_ok as i64 - ts.len() as i64 - other_seen.len() as i64;
        println!(
            "robot: {} executed, {} held (t {:?}..{:?}), {} links, first hold {first_hold:.2} s after the cut, resumed {resumed:.2} s after the restore; \
             other client: 40/40 in order, slowest {slowest:?}; server: {session_ok} session frames answered, {unexecuted} answered but not executed (lost in the cut); \
             abandoned connection {:?} freed {}",
            ts.len(),
            held.len(),
            held.first(),
            held.last(),
            done["links"],
            before_cut,
            freed_after.map_or("(not checked)".to_string(), |s| format!("{s:.2} s after the restore")),
        );
        for l in metrics.lines().filter(|l| l.contains("grpc_session") || l.starts_with("vla_dropped_total")) {
            println!("  {l}");
        }
        assert!((0..=1 + spurious.len() as i64).contains(&unexecuted), "the server answered {unexecuted} session frames nobody executed");
        if before_cut.is_some() {
            assert!(freed_after.is_some(), "the server still holds the abandoned connection {before_cut:?} 30 s after the restore");
        }
    })
    .await
}

// ---------------------------------------------------------------------------------------------
// 5. The compose project of the two-host workstation comes up, and the GPU one parses.

/// `docker-compose` (v1), or `docker compose` (v2), whichever runs.
fn compose_command() -> Option<Vec<String>> {
    [vec!["docker-compose"], vec!["docker", "compose"]].into_iter().find_map(|c| {
        let mut args = c[1..].to_vec();
        args.push("version");
        run(c[0], &args, Duration::from_secs(30)).ok().then(|| c.iter().map(|s| s.to_string()).collect())
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_compose_workstation_comes_up_and_its_robot_runs_its_loop() {
    let Some(_lock) = docker_or_skip().await else { return };
    let Some(cmd) = compose_command() else {
        vla_testkit::skip("container e2e: docker/compose.robot.yaml", "neither docker-compose nor docker compose runs", vla_testkit::Missing::Environment);
        return;
    };
    within(SCENARIO_TIMEOUT, async {
        let mut scene = Scene::new("compose");
        let compose = |args: &[&str], env: &[(&str, String)], limit: u64| {
            let mut all: Vec<&str> = cmd[1..].iter().map(String::as_str).collect();
            all.extend_from_slice(args);
            let o = run_env(&cmd[0], &all, env, Duration::from_secs(limit));
            (o.ok(), o.text())
        };
        // Both compose files parse (the GPU one cannot run here: no GPU, no CUDA image).
        for file in ["docker/compose.yaml", "docker/compose.robot.yaml"] {
            let path = repo_root().join(file);
            let (ok, text) = compose(&["-f", path.to_str().unwrap(), "config", "-q"], &[], 30);
            assert!(ok, "{file} does not parse: {text}");
        }

        let file = repo_root().join("docker/compose.robot.yaml").to_str().unwrap().to_string();
        let project = scene.prefix.replace('-', "");
        scene.compose = Some((cmd.clone(), project.clone(), file.clone()));
        let (rest, grpc) = (free_port(), free_port());
        let env = [("VLA_REST_PORT", rest.to_string()), ("VLA_GRPC_PORT", grpc.to_string()), ("ROBOT_STEPS", "30".to_string())];
        let t0 = Instant::now();
        let (ok, text) = compose(&["-p", &project, "-f", &file, "up", "-d"], &env, 120);
        assert!(ok, "compose up: {text}");
        let id = |service: &str| compose(&["-p", &project, "-f", &file, "ps", "-q", service], &env, 30).1.trim().to_string();
        let (server, robot) = (id("vla-server"), id("robot"));
        assert!(!server.is_empty() && !robot.is_empty(), "compose ps: server {server:?}, robot {robot:?}");

        // The host reaches the server on the published loopback port only.
        let http = reqwest::Client::new();
        let mut ready = false;
        while !ready && t0.elapsed() < READY_TIMEOUT {
            ready = http.get(format!("http://127.0.0.1:{rest}/readyz")).send().await.is_ok_and(|r| r.status() == 200);
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(ready, "the compose server never answered /readyz on 127.0.0.1:{rest}:\n{}", logs(&server));
        assert_eq!(inspect(&server, "{{range $p, $b := .NetworkSettings.Ports}}{{range $b}}{{.HostIp}} {{end}}{{end}}").trim(), "127.0.0.1 127.0.0.1");

        // The robot's 30 steps take 3 s; the budget starts once the server answers, since
        // `compose up` itself can be slow on a loaded machine.
        let served = Instant::now();
        while inspect(&robot, "{{.State.Running}}") == "true" {
            assert!(served.elapsed() < Duration::from_secs(90), "the compose robot did not finish:\n{}", logs(&robot));
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let events = robot_events(&robot);
        let done = events.iter().find(|e| e["event"] == "done").unwrap_or_else(|| panic!("no done line:\n{}", logs(&robot)));
        println!("compose workstation: up and robot done in {:.1} s: {done}", t0.elapsed().as_secs_f64());
        assert_eq!(inspect(&robot, "{{.State.ExitCode}}"), "0", "{}", logs(&robot));
        assert_eq!(done["duplicates"], 0);
        assert!(done["executed"].as_u64().unwrap() >= 25, "{done}");
        // The robot's network is internal: nothing outside the project is reachable from it.
        let nets = inspect(&robot, "{{range $n, $v := .NetworkSettings.Networks}}{{$n}} {{end}}");
        let net = nets.trim();
        assert_eq!(inspect(net, "{{.Internal}}"), "true", "robot network {net}");
    })
    .await
}
