//! The connection edge both listeners share (gRPC's, REST's, or the one of `--http same`):
//! hyper serves HTTP/1.1 and HTTP/2 on each accepted socket under limits that a client which
//! connects and then stalls cannot outlast:
//!
//! - at most `max_connections` at once: past it a new socket is closed at once, so the
//!   process keeps file descriptors for its sessions, and a flood of connections that never
//!   send a request cannot lock clients out for longer than the header timeout;
//! - `header_timeout`: a connection must speak within it: send its first request's headers
//!   (HTTP/1.1, and every later request's too through hyper's own timer), or the HTTP/2
//!   connection preface; else it is closed;
//! - `idle_timeout`: a connection with no request in flight for that long is shut down
//!   gracefully (HTTP/2 GOAWAY); a request in flight (a frame stream, a long CloseSession)
//!   keeps it however quiet it is, and HTTP/2 keep-alive pings end connections whose peer has
//!   vanished. An idle HTTP/1.1 keep-alive connection goes sooner, at the header timeout:
//!   hyper times the next request's headers from the end of the previous response.
//!
//! Not bounded here: how long a request in flight may take. An anonymous client can hold its
//! connections with calls that never end (`grpc.health.v1.Health/Watch`, a reflection stream,
//! a unary call whose message never comes), so the cap, not the timeouts, is what protects the
//! process from such a client (see the notes of issue 36).
//!
//! hyper answers requests it cannot parse itself (400, 414, 431, with an empty body): those
//! answers are rewritten here into `application/problem+json` like every other error.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::http::Request;
use bytes::Bytes;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Instant;
use tower::ServiceExt;

use super::metrics::Metrics;
use super::throttle::LogThrottle;

/// `geogs serve --header-timeout-s`, `--idle-connection-timeout-s`, `--max-connections`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConnectionLimits {
    pub header_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
}

/// Defaults: 10 s for a request's headers (nginx's `client_header_timeout` is 60 s, Apache's
/// `RequestReadTimeout` 20 s; a gRPC client sends its preface at once), 120 s idle (gRPC
/// clients reconnect on GOAWAY), 1024 connections (16 sessions need a few each).
impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(120),
            max_connections: 1024,
        }
    }
}

/// HTTP/2 keep-alive: a ping after this much silence, and the connection closed when its
/// answer takes longer than as much again.
const KEEP_ALIVE: Duration = Duration::from_secs(20);

/// After a graceful shutdown (idle or drain) starts, a connection whose client ignores it is
/// closed this long after nothing is in flight any more.
const GOAWAY_GRACE: Duration = Duration::from_secs(5);

/// The HTTP/2 client connection preface (RFC 9113 §3.4).
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// What a connection's task and its socket and requests tell each other.
#[derive(Default)]
struct ConnState {
    /// A request arrived or the HTTP/2 preface was read: the header timeout no longer applies.
    spoke: AtomicBool,
    /// Bytes of the HTTP/2 preface matched so far (`usize::MAX`: not HTTP/2).
    preface: AtomicUsize,
    /// Requests whose response body has not finished.
    in_flight: AtomicUsize,
    /// When the last request finished (or the connection was accepted).
    idle_since: Mutex<Option<Instant>>,
    /// Wakes the connection's task when any of the above changes.
    changed: tokio::sync::Notify,
}

impl ConnState {
    fn new() -> Arc<Self> {
        let s = Self::default();
        *s.idle_since.lock().unwrap() = Some(Instant::now());
        Arc::new(s)
    }

    fn request_started(self: &Arc<Self>) -> InFlight {
        self.in_flight.fetch_add(1, Ordering::SeqCst);
        if !self.spoke.swap(true, Ordering::SeqCst) {
            self.changed.notify_one();
        }
        InFlight(self.clone())
    }

    /// Watches the first bytes a client sends for the HTTP/2 preface.
    fn saw_bytes(&self, bytes: &[u8]) {
        let matched = self.preface.load(Ordering::Relaxed);
        if matched >= H2_PREFACE.len() || bytes.is_empty() {
            return;
        }
        let want = &H2_PREFACE[matched..];
        let n = want.len().min(bytes.len());
        if bytes[..n] != want[..n] {
            self.preface.store(usize::MAX, Ordering::Relaxed);
            return;
        }
        self.preface.store(matched + n, Ordering::Relaxed);
        if matched + n == H2_PREFACE.len() && !self.spoke.swap(true, Ordering::SeqCst) {
            self.changed.notify_one();
        }
    }

    /// When the connection is to be closed (`Some(_, true)`: it never spoke) or shut down
    /// (idle), if nothing changes before.
    fn deadline(&self, accepted: Instant, limits: &ConnectionLimits) -> Option<(Instant, bool)> {
        if !self.spoke.load(Ordering::SeqCst) {
            return Some((accepted + limits.header_timeout, true));
        }
        if self.in_flight.load(Ordering::SeqCst) > 0 {
            return None;
        }
        let since = (*self.idle_since.lock().unwrap())?;
        Some((since + limits.idle_timeout, false))
    }
}

/// A request in flight on a connection, until its response body is done (or dropped).
struct InFlight(Arc<ConnState>);

impl Drop for InFlight {
    fn drop(&mut self) {
        *self.0.idle_since.lock().unwrap() = Some(Instant::now());
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
        self.0.changed.notify_one();
    }
}

/// A response body that holds its request's [`InFlight`] until it is finished.
struct TrackedBody {
    inner: Body,
    _in_flight: InFlight,
}

impl http_body::Body for TrackedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The socket as hyper sees it: reads are watched for the HTTP/2 preface, and a response
/// hyper writes on its own (a parse error's empty 4xx) is replaced by a problem+json one.
struct EdgeIo {
    inner: TcpStream,
    state: Arc<ConnState>,
    /// Bytes of a replacement response still to be written.
    pending: Vec<u8>,
    /// A replacement was written: hyper closes the connection after its error response, and
    /// anything more it writes belongs to the response that was replaced.
    replaced: bool,
}

impl EdgeIo {
    fn drain_pending(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        while !self.pending.is_empty() {
            let n = std::task::ready!(Pin::new(&mut self.inner).poll_write(cx, &self.pending))?;
            if n == 0 {
                return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()));
            }
            self.pending.drain(..n);
        }
        Poll::Ready(Ok(()))
    }
}

impl AsyncRead for EdgeIo {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = &r {
            self.state.saw_bytes(&buf.filled()[before..]);
        }
        r
    }
}

impl AsyncWrite for EdgeIo {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        std::task::ready!(self.drain_pending(cx))?;
        if self.replaced {
            return Poll::Ready(Ok(buf.len()));
        }
        // Only on HTTP/1 connections (hyper's HTTP/2 errors are frames, and a DATA frame's
        // payload could begin with anything).
        let http1 = self.state.preface.load(Ordering::Relaxed) == usize::MAX;
        if let Some(problem) = replace_automatic_error(buf).filter(|_| http1) {
            self.pending = problem;
            self.replaced = true;
            // Written (or failed) on the next write, flush or shutdown.
            let _ = self.drain_pending(cx)?;
            return Poll::Ready(Ok(buf.len()));
        }
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.drain_pending(cx))?;
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        std::task::ready!(self.drain_pending(cx))?;
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// A replacement for `head` if it is an HTTP/1 error response hyper wrote by itself: one of
/// the statuses hyper answers unparsable requests with (400, 414, 431), `content-length: 0`,
/// no `content-type` (every response of the service has one) and nothing after the head.
/// hyper writes such a head in one write, as the writer is not vectored.
pub fn replace_automatic_error(head: &[u8]) -> Option<Vec<u8>> {
    let rest = head.strip_prefix(b"HTTP/1.")?;
    let end = head.windows(4).position(|w| w == b"\r\n\r\n")?;
    let status: u16 = std::str::from_utf8(rest.get(2..5)?).ok()?.parse().ok()?;
    if !matches!(status, 400 | 414 | 431) || head.len() != end + 4 {
        return None;
    }
    let text = String::from_utf8_lossy(&head[..end]).to_ascii_lowercase();
    if text.contains("\r\ncontent-type:") || !text.contains("\r\ncontent-length: 0") {
        return None;
    }
    let status = axum::http::StatusCode::from_u16(status).ok()?;
    let detail = match status.as_u16() {
        414 => "the request's target (path and query) is too long",
        431 => "the request's header section is too large",
        _ => "the request is not valid HTTP/1.1",
    };
    let body = super::problem::Problem::new(status, detail).body_json();
    Some(
        format!(
            "HTTP/1.1 {} {}\r\ncontent-type: {}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            status.as_u16(),
            status.canonical_reason().unwrap_or("Error"),
            super::problem::PROBLEM_JSON,
            body.len()
        )
        .into_bytes(),
    )
}

/// What a listener speaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocols {
    /// gRPC's own listener: HTTP/2 only, as gRPC needs (an HTTP/1.1 client is refused at its
    /// first bytes).
    Http2,
    /// REST, alone or with gRPC (`--http same`): HTTP/1.1 and HTTP/2.
    Http1And2,
}

/// Serves `app` on `listener` under `limits` until `shutdown` resolves, then shuts every
/// connection down gracefully and returns once they are closed.
pub async fn serve(
    listener: TcpListener,
    app: axum::Router,
    protocols: Protocols,
    limits: ConnectionLimits,
    metrics: Arc<Metrics>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let permits = Arc::new(tokio::sync::Semaphore::new(limits.max_connections.max(1)));
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut connections = tokio::task::JoinSet::new();
    let local = listener.local_addr().ok();
    let refusals = LogThrottle::new(Duration::from_secs(10), 5);
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            _ = &mut shutdown => break,
            a = listener.accept() => a,
        };
        while connections.try_join_next().is_some() {}
        let (stream, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // Out of file descriptors, say: the sockets waiting in the backlog stay there
                // until a connection closes; retrying at once would spin.
                if let Some(suppressed) = refusals.allow() {
                    tracing::warn!(error = %e, suppressed, "cannot accept a connection");
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            metrics.connections_refused.fetch_add(1, Ordering::Relaxed);
            if let Some(suppressed) = refusals.allow() {
                tracing::warn!(
                    limit = limits.max_connections,
                    suppressed,
                    "connection refused: the server's connection limit is reached"
                );
            }
            drop(stream);
            continue;
        };
        let _ = stream.set_nodelay(true);
        let (app, stop, metrics) = (app.clone(), stop_rx.clone(), metrics.clone());
        connections.spawn(async move {
            serve_one(stream, peer, local, app, protocols, limits, metrics, stop).await;
            drop(permit);
        });
    }
    // New clients get a refusal at once, not a handshake nobody accepts.
    drop(listener);
    let _ = stop_tx.send(true);
    while connections.join_next().await.is_some() {}
    Ok(())
}

/// One connection, from accept to close.
#[allow(clippy::too_many_arguments)]
async fn serve_one(
    stream: TcpStream,
    peer: SocketAddr,
    local: Option<SocketAddr>,
    app: axum::Router,
    protocols: Protocols,
    limits: ConnectionLimits,
    metrics: Arc<Metrics>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let accepted = Instant::now();
    let state = ConnState::new();
    let io = EdgeIo {
        inner: stream,
        state: state.clone(),
        pending: Vec::new(),
        replaced: false,
    };
    let st = state.clone();
    let service = hyper::service::service_fn(move |req: Request<hyper::body::Incoming>| {
        let in_flight = st.request_started();
        let mut req = req.map(Body::new);
        // Where the request came from, for tonic's `remote_addr()` and axum's `ConnectInfo`.
        req.extensions_mut()
            .insert(tonic::transport::server::TcpConnectInfo {
                local_addr: local,
                remote_addr: Some(peer),
            });
        req.extensions_mut()
            .insert(axum::extract::ConnectInfo(peer));
        let app = app.clone();
        async move {
            let resp = app.oneshot(req).await?;
            Ok::<_, std::convert::Infallible>(resp.map(|inner| {
                Body::new(TrackedBody {
                    inner,
                    _in_flight: in_flight,
                })
            }))
        }
    });
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    if protocols == Protocols::Http2 {
        builder = builder.http2_only();
    }
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        // One write per response head, so that `replace_automatic_error` sees it whole.
        .writev(false);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(KEEP_ALIVE)
        .keep_alive_timeout(KEEP_ALIVE);
    let conn = builder.serve_connection(TokioIo::new(io), service);
    tokio::pin!(conn);
    // Set once a graceful shutdown started: the connection then closes when it ends, or
    // GOAWAY_GRACE after nothing is in flight.
    let mut going_away = false;
    loop {
        let changed = state.changed.notified();
        let deadline = if going_away {
            let idle = state.in_flight.load(Ordering::SeqCst) == 0;
            let since = *state.idle_since.lock().unwrap();
            since
                .filter(|_| idle)
                .map(|t| (t.max(accepted) + GOAWAY_GRACE, false))
        } else {
            state.deadline(accepted, &limits)
        };
        let sleep = async {
            match deadline {
                Some((t, _)) => tokio::time::sleep_until(t).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!(%peer, error = %e, "connection ended with an error");
                }
                return;
            }
            _ = stop.wait_for(|s| *s), if !going_away => {
                // A connection that has not spoken has nothing in flight, and on the shared
                // listener its protocol is not known yet (a shutdown then would reach only
                // the HTTP/1 side): closed at once.
                if !state.spoke.load(Ordering::SeqCst) {
                    return;
                }
                conn.as_mut().graceful_shutdown();
                going_away = true;
                *state.idle_since.lock().unwrap() = Some(Instant::now());
            }
            _ = sleep => {
                // The connection may have moved on in the poll that woke this branch.
                let now = match going_away {
                    true => state.in_flight.load(Ordering::SeqCst) == 0,
                    false => state.deadline(accepted, &limits) == deadline,
                };
                if !now {
                    continue;
                }
                if going_away {
                    // GOAWAY sent and ignored past its grace.
                    return;
                }
                if deadline.is_some_and(|(_, never_spoke)| never_spoke) {
                    metrics.connections_timed_out.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(%peer, "connection closed: no request within the header timeout");
                    return;
                }
                tracing::debug!(%peer, "idle connection shut down");
                conn.as_mut().graceful_shutdown();
                going_away = true;
                *state.idle_since.lock().unwrap() = Some(Instant::now());
            }
            _ = changed => {}
        }
    }
}
