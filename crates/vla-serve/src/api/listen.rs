//! Connection-level limits for every listener, which `axum::serve` and tonic's defaults lack:
//! a cap on open connections in all and per client address (over it, a fast refusal), a
//! header-read timeout that is also the HTTP keep-alive idle limit, and for gRPC an
//! inactivity timeout with server keepalive pings (a client that sends only the preface, or
//! nothing, is dropped). On stop, HTTP connections with no request in flight close at once;
//! only real work is drained.

use std::collections::HashMap;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::sync::watch;

use crate::config::ServerConfig;

/// Open connections, in all and per client address, shared by every listener.
pub struct Gate {
    max_total: usize,
    max_per_client: usize,
    open: Mutex<HashMap<IpAddr, usize>>,
    total: AtomicUsize,
    /// Connections closed since the allocator last gave memory back.
    closed: AtomicUsize,
}

/// One admitted connection; dropping it frees its place.
pub struct Ticket {
    gate: Arc<Gate>,
    ip: IpAddr,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut open = self.gate.open.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(n) = open.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.remove(&self.ip);
            }
        }
        self.gate.total.fetch_sub(1, Ordering::Relaxed);
        self.gate.closed.fetch_add(1, Ordering::Relaxed);
    }
}

impl Gate {
    pub fn new(cfg: &ServerConfig) -> Arc<Self> {
        Arc::new(Self {
            max_total: cfg.max_connections,
            max_per_client: cfg.max_connections_per_client,
            open: Mutex::new(HashMap::new()),
            total: AtomicUsize::new(0),
            closed: AtomicUsize::new(0),
        })
    }

    /// A place for a connection from `ip`, or `None` over either cap.
    pub fn admit(self: &Arc<Self>, ip: IpAddr) -> Option<Ticket> {
        let mut open = self.open.lock().unwrap_or_else(PoisonError::into_inner);
        let mine = open.get(&ip).copied().unwrap_or(0);
        if self.total.load(Ordering::Relaxed) >= self.max_total || mine >= self.max_per_client {
            return None;
        }
        open.insert(ip, mine + 1);
        self.total.fetch_add(1, Ordering::Relaxed);
        Some(Ticket { gate: self.clone(), ip })
    }

    pub fn open_connections(&self) -> usize {
        self.total.load(Ordering::Relaxed)
    }

    /// After many connections have closed, hands the heap's free memory back to the kernel:
    /// the allocator is told to keep freed memory for the model's activations
    /// (`M_TRIM_THRESHOLD`), which would otherwise keep a flood's connection buffers too.
    pub async fn trim_after_floods(self: Arc<Self>) {
        const EVERY: Duration = Duration::from_secs(5);
        const AFTER_CLOSED: usize = 64;
        loop {
            tokio::time::sleep(EVERY).await;
            if self.closed.load(Ordering::Relaxed) >= AFTER_CLOSED {
                self.closed.store(0, Ordering::Relaxed);
                trim_heap();
            }
        }
    }
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn trim_heap() {
    // SAFETY: malloc_trim only returns free pages of glibc's arenas to the kernel.
    let released = unsafe { libc::malloc_trim(0) };
    tracing::debug!(released, "gave freed connection memory back");
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn trim_heap() {}

/// The JSON 503 an HTTP client over the cap gets before the connection closes.
fn refusal() -> Vec<u8> {
    let body = r#"{"error": {"code": "unavailable", "message": "too many open connections; retry later", "field": null}}"#;
    format!("HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{body}", body.len())
        .into_bytes()
}

/// Serves `router` over HTTP/1.1 on `listener` (plain or TLS) under `gate`, until `stop`.
pub async fn serve_http<L>(mut listener: L, router: axum::Router, gate: Arc<Gate>, header_timeout: Duration, stop: watch::Receiver<bool>)
where
    L: axum::serve::Listener<Addr = SocketAddr>,
{
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.timer(TokioTimer::new()).header_read_timeout(header_timeout).keep_alive(true);
    let mut conns = tokio::task::JoinSet::new();
    let mut stopping = stop.clone();
    loop {
        // Finished connections are reaped at once: an unjoined task keeps its memory.
        let (io, peer) = tokio::select! {
            conn = listener.accept() => conn,
            Some(_) = conns.join_next(), if !conns.is_empty() => continue,
            _ = stopping.wait_for(|s| *s) => break,
        };
        let Some(ticket) = gate.admit(peer.ip()) else {
            tracing::debug!(%peer, "connection refused: over the connection cap");
            tokio::spawn(refuse(io));
            continue;
        };
        conns.spawn(serve_one(builder.clone(), io, router.clone(), ticket, stop.clone()));
    }
    // Idle connections have closed themselves on the stop signal; wait for the busy ones.
    while conns.join_next().await.is_some() {}
}

/// Tells an over-cap client why, briefly, then closes.
async fn refuse<I: AsyncWrite + Unpin>(mut io: I) {
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let _ = io.write_all(&refusal()).await;
        let _ = io.shutdown().await;
    })
    .await;
}

/// One connection until it ends. On stop, a connection with no request in flight (idle, or
/// still sending its headers) closes at once; a busy one finishes its request, then closes.
async fn serve_one<I>(builder: hyper::server::conn::http1::Builder, io: I, router: axum::Router, _ticket: Ticket, mut stop: watch::Receiver<bool>)
where
    I: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    use tower::ServiceExt;
    let busy = Arc::new(AtomicUsize::new(0));
    let in_flight = busy.clone();
    let service = hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
        let (router, in_flight) = (router.clone(), in_flight.clone());
        async move {
            in_flight.fetch_add(1, Ordering::SeqCst);
            let answer = router.oneshot(req).await;
            in_flight.fetch_sub(1, Ordering::SeqCst);
            answer
        }
    });
    let conn = builder.serve_connection(TokioIo::new(io), service).with_upgrades();
    tokio::pin!(conn);
    tokio::select! {
        _ = conn.as_mut() => return,
        _ = stop.wait_for(|s| *s) => {}
    }
    if busy.load(Ordering::SeqCst) == 0 {
        return;
    }
    conn.as_mut().graceful_shutdown();
    let _ = conn.await;
}

/// A gRPC connection under the gate: it holds its place while open, and reading nothing for
/// `idle` ends it (server keepalive pings keep a live client talking).
pub struct Counted {
    inner: tokio::net::TcpStream,
    idle: Duration,
    quiet: Pin<Box<tokio::time::Sleep>>,
    _ticket: Ticket,
}

impl Counted {
    pub fn new(inner: tokio::net::TcpStream, ticket: Ticket, idle: Duration) -> Self {
        Self { inner, idle, quiet: Box::pin(tokio::time::sleep(idle)), _ticket: ticket }
    }
}

impl AsyncRead for Counted {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    let until = tokio::time::Instant::now() + self.idle;
                    self.quiet.as_mut().reset(until);
                }
                Poll::Ready(r)
            }
            Poll::Pending => match self.quiet.as_mut().poll(cx) {
                Poll::Ready(()) => Poll::Ready(Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "gRPC connection idle"))),
                Poll::Pending => Poll::Pending,
            },
        }
    }
}

impl AsyncWrite for Counted {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

/// gRPC's accepted connections under the gate; over the cap a connection is closed at once.
pub fn grpc_incoming(listener: tokio::net::TcpListener, gate: Arc<Gate>, idle: Duration) -> impl tokio_stream::Stream<Item = std::io::Result<Counted>> {
    let accepted = tokio_stream::wrappers::TcpListenerStream::new(listener);
    tokio_stream::StreamExt::filter_map(accepted, move |conn| match conn {
        Err(e) => Some(Err(e)),
        Ok(tcp) => {
            let ip = tcp.peer_addr().map(|a| a.ip()).unwrap_or(IpAddr::from([0, 0, 0, 0]));
            match gate.admit(ip) {
                Some(ticket) => Some(Ok(Counted::new(tcp, ticket, idle))),
                None => {
                    tracing::debug!(%ip, "gRPC connection refused: over the connection cap");
                    None
                }
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gate_caps_per_client_and_in_all_and_frees_on_drop() {
        let cfg = ServerConfig { max_connections: 3, max_connections_per_client: 2, ..ServerConfig::default() };
        let gate = Gate::new(&cfg);
        let (a, b) = (IpAddr::from([10, 0, 0, 1]), IpAddr::from([10, 0, 0, 2]));
        let a1 = gate.admit(a);
        let a2 = gate.admit(a);
        assert!(a1.is_some() && a2.is_some());
        assert!(gate.admit(a).is_none(), "per-client cap");
        let b1 = gate.admit(b);
        assert!(b1.is_some());
        assert!(gate.admit(b).is_none(), "total cap");
        drop(a1);
        assert_eq!(gate.open_connections(), 2);
        assert!(gate.admit(b).is_some(), "a freed place is reusable");
    }

    #[test]
    fn the_refusal_is_a_complete_json_response() {
        let bytes = refusal();
        let text = std::str::from_utf8(&bytes).unwrap_or_default();
        let (head, body) = text.split_once("\r\n\r\n").unwrap_or_default();
        assert!(head.contains(&format!("content-length: {}", body.len())), "{head}");
        let v: serde_json::Value = serde_json::from_str(body).unwrap_or_default();
        assert_eq!(v["error"]["code"], "unavailable");
    }
}
