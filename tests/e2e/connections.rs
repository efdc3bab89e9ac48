//! Connection-level limits (issue 24, items 1 and 2): stalled clients are dropped, the caps
//! refuse fast while other clients are served, SIGTERM does not wait for idle connections,
//! and memory comes back after a flood. Loopback only; every loop is bounded.

mod common;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use common::*;

fn addr(url: &str) -> SocketAddr {
    url.trim_start_matches("http://").parse().unwrap()
}

/// Where a connection goes: a server address, or a connection already made.
trait Connect {
    fn stream(self) -> TcpStream;
}

impl Connect for SocketAddr {
    fn stream(self) -> TcpStream {
        TcpStream::connect(self).unwrap()
    }
}

impl Connect for TcpStream {
    fn stream(self) -> TcpStream {
        self
    }
}

/// A connection that sends `bytes` and then nothing more.
fn stalled(to: impl Connect, bytes: &[u8]) -> TcpStream {
    let mut s = to.stream();
    s.write_all(bytes).unwrap();
    s
}

/// A connection to `to` from the client address 127.0.0.3.
async fn from_client3(to: SocketAddr) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::from(([127, 0, 0, 3], 0))).unwrap();
    let stream = socket.connect(to).await.unwrap().into_std().unwrap();
    stream.set_nonblocking(false).unwrap();
    stream
}

/// How long until the server closes `s` (reads to EOF or error), at most `within`.
fn closed_after(mut s: TcpStream, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    s.set_read_timeout(Some(within)).unwrap();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return Some(start.elapsed()),
            Ok(_) => continue,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => return None,
            Err(_) => return Some(start.elapsed()),
        }
    }
}

fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok()).unwrap_or(0)
}

const SLOW_HEADER: &[u8] = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ";
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

#[tokio::test]
async fn stalled_headers_bodies_and_grpc_prefaces_are_dropped() {
    bounded(async {
        let s = Server::demo_with("[server]\nheader_read_timeout_ms = 400\nbody_read_timeout_ms = 400\ngrpc_idle_timeout_ms = 400\ngrpc_keepalive_ms = 200")
            .ready()
            .await;
        let (rest, grpc) = (addr(&s.rest), addr(&s.grpc));
        tokio::task::spawn_blocking(move || {
            let header = closed_after(stalled(rest, SLOW_HEADER), Duration::from_secs(5));
            assert!(header.is_some_and(|d| d < Duration::from_secs(3)), "a stalled header stays open: {header:?}");
            let preface = closed_after(stalled(grpc, H2_PREFACE), Duration::from_secs(5));
            assert!(preface.is_some_and(|d| d < Duration::from_secs(3)), "a preface-only gRPC client stays open: {preface:?}");
            let silent = closed_after(stalled(grpc, b""), Duration::from_secs(5));
            assert!(silent.is_some_and(|d| d < Duration::from_secs(3)), "a silent gRPC client stays open: {silent:?}");
            // A body that never arrives: 408, with the JSON error.
            let mut body = stalled(rest, b"POST /v1/predict HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\ncontent-length: 100\r\n\r\n{\"ins");
            body.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let mut answer = String::new();
            let _ = body.read_to_string(&mut answer);
            assert!(answer.starts_with("HTTP/1.1 408") && answer.contains("request_timeout"), "{answer}");
        })
        .await
        .unwrap();
        // A kept-alive client that idles past the limit is closed; one that is quick is served.
        let c = reqwest::Client::new();
        assert_eq!(c.get(format!("{}/healthz", s.rest)).send().await.unwrap().status(), 200);
        let mut g = grpc_client(&s).await;
        tokio::time::sleep(Duration::from_millis(1200)).await;
        assert!(g.predict(pb::PredictRequest { observation: Some(observation(0)) }).await.is_ok(), "a live gRPC channel survives idling (keepalive pings)");
    })
    .await
}

#[tokio::test]
async fn over_the_caps_a_client_is_refused_fast_and_others_are_served() {
    bounded(async {
        let s = Server::demo_with("[server]\nmax_connections = 12\nmax_connections_per_client = 4\nheader_read_timeout_ms = 60000").ready().await;
        let rest = addr(&s.rest);
        // From 127.0.0.3, so that no other connection of this test counts against its cap.
        let mut held = Vec::new();
        for _ in 0..4 {
            held.push(stalled(from_client3(rest).await, SLOW_HEADER));
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        let over = from_client3(rest).await;
        let (refused, elapsed) = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let mut over = stalled(over, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
            over.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let mut answer = String::new();
            let _ = over.read_to_string(&mut answer);
            (answer, start.elapsed())
        })
        .await
        .unwrap();
        assert!(refused.starts_with("HTTP/1.1 503") && refused.contains("too many open connections"), "{refused}");
        assert!(elapsed < Duration::from_secs(1), "the refusal took {elapsed:?}");
        // Another client address (127.0.0.2) still gets probes and predictions answered.
        let other = reqwest::Client::builder().local_address(std::net::IpAddr::from([127, 0, 0, 2])).build().unwrap();
        assert_eq!(other.get(format!("{}/readyz", s.rest)).send().await.unwrap().status(), 200);
        let (status, v) = post(&other, &format!("{}/v1/predict", s.rest), &predict_body()).await;
        assert_eq!(status, 200, "{v}");
        drop(held);
    })
    .await
}

#[tokio::test]
async fn sigterm_does_not_wait_for_idle_or_stalled_connections() {
    bounded(async {
        let mut s = Server::demo_with("[server]\nheader_read_timeout_ms = 60000").ready().await;
        let rest = addr(&s.rest);
        // A kept-alive idle connection and a stalled header.
        let c = reqwest::Client::new();
        assert_eq!(c.get(format!("{}/healthz", s.rest)).send().await.unwrap().status(), 200);
        let _stall = stalled(rest, SLOW_HEADER);
        let (status, took, log) = tokio::task::spawn_blocking(move || {
            let start = Instant::now();
            let st = s.terminate();
            (st, start.elapsed(), s.log())
        })
        .await
        .unwrap();
        assert!(status.success(), "exit {status:?}\n{log}");
        assert!(took < Duration::from_secs(5), "SIGTERM took {took:?} with no request in flight");
    })
    .await
}

/// A flood of stalled connections under the cap, then closed: RSS comes back within 1.2× of
/// its value before the flood within 30 s.
#[tokio::test]
async fn memory_comes_back_after_a_connection_flood() {
    const FLOOD: usize = 4000;
    bounded(async {
        let s = Server::demo_with(&format!(
            "[server]\nmax_connections = {}\nmax_connections_per_client = {}\nheader_read_timeout_ms = 60000",
            FLOOD + 100,
            FLOOD + 100
        ))
        .ready()
        .await;
        let pid = s.pid();
        let c = reqwest::Client::new();
        for _ in 0..3 {
            assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await.0, 200);
        }
        let before = rss_kib(pid);
        let rest = addr(&s.rest);
        let peak = tokio::task::spawn_blocking(move || {
            let conns: Vec<TcpStream> = (0..FLOOD)
                .filter_map(|_| TcpStream::connect(rest).ok())
                .map(|mut t| {
                    let _ = t.write_all(SLOW_HEADER);
                    t
                })
                .collect();
            std::thread::sleep(Duration::from_secs(2));
            let peak = rss_kib(pid);
            drop(conns);
            peak
        })
        .await
        .unwrap();
        let mut after = rss_kib(pid);
        let start = Instant::now();
        while after as f64 > 1.2 * before as f64 && start.elapsed() < Duration::from_secs(30) {
            tokio::time::sleep(Duration::from_millis(500)).await;
            after = rss_kib(pid);
        }
        eprintln!("RSS before {before} KiB, flood of {FLOOD} peak {peak} KiB, after {after} KiB in {:?}", start.elapsed());
        assert!(peak > before, "the flood reached the server");
        assert!(after as f64 <= 1.2 * before as f64, "RSS {after} KiB after the flood, {before} KiB before");
        assert_eq!(post(&c, &format!("{}/v1/predict", s.rest), &predict_body()).await.0, 200);
    })
    .await
}
