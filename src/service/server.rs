//! One server's listeners and how they shut down: gRPC, and REST on its own port or on
//! gRPC's (`--http same`: tonic and axum share hyper, so one HTTP/2-capable listener routes
//! `/geogs.v1.Reconstruction/…`, health and reflection to tonic and everything else to the
//! REST router). Used by `geogs serve`, `geogs demo` and the tests, so all three run the same
//! server.

use std::future::Future;
use std::net::SocketAddr;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use super::{bind, close_grace, drain_on, grpc_routes, rest, spawn_housekeeping, SessionManager};

/// Where REST listens (`geogs serve --http`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HttpListen {
    /// No REST.
    Off,
    /// Its own address.
    Addr(SocketAddr),
    /// gRPC's listener (`same`).
    SameAsGrpc,
}

impl FromStr for HttpListen {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "same" {
            return Ok(HttpListen::SameAsGrpc);
        }
        s.parse().map(HttpListen::Addr).map_err(|_| {
            format!("expected an address such as 127.0.0.1:8080, or `same`; got {s:?}")
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("gRPC server: {0}")]
    Grpc(#[source] std::io::Error),
    #[error("HTTP server: {0}")]
    Http(#[source] std::io::Error),
    #[error("server task ended abnormally: {0}")]
    Task(#[from] tokio::task::JoinError),
}

/// Bound listeners, not yet serving: the addresses (port 0 resolved) are known before the
/// first request, so callers can print them or connect to them.
pub struct Listeners {
    grpc: TcpListener,
    http: Option<TcpListener>,
    same: bool,
    pub grpc_addr: SocketAddr,
    /// REST's address (gRPC's with `SameAsGrpc`), if REST is on.
    pub http_addr: Option<SocketAddr>,
}

impl Listeners {
    pub async fn bind(grpc: SocketAddr, http: HttpListen) -> Result<Self, ServeError> {
        let (g, grpc_addr) = bind(grpc)
            .await
            .map_err(|source| ServeError::Bind { addr: grpc, source })?;
        let (h, http_addr, same) = match http {
            HttpListen::Off => (None, None, false),
            HttpListen::SameAsGrpc => (None, Some(grpc_addr), true),
            HttpListen::Addr(a) => {
                let (l, addr) = bind(a)
                    .await
                    .map_err(|source| ServeError::Bind { addr: a, source })?;
                (Some(l), Some(addr), false)
            }
        };
        Ok(Self {
            grpc: g,
            http: h,
            same,
            grpc_addr,
            http_addr,
        })
    }

    /// Serves until `shutdown` resolves, then drains (see `serve_grpc`) and returns once every
    /// session is finished. REST on its own port goes on while gRPC drains (clients fetch
    /// results) and stops after it.
    pub async fn serve(
        self,
        manager: Arc<SessionManager>,
        shutdown: impl Future<Output = ()> + Send + 'static,
        drain_timeout: Duration,
    ) -> Result<(), ServeError> {
        if self.same {
            return serve_shared(manager, self.grpc, shutdown, drain_timeout).await;
        }
        let (stop_http, http_stopped) = tokio::sync::oneshot::channel::<()>();
        let http = self.http.map(|l| {
            tokio::spawn(rest::serve_http(manager.clone(), l, async {
                let _ = http_stopped.await;
            }))
        });
        let grpc = super::serve_grpc(manager, self.grpc, shutdown, drain_timeout).await;
        let _ = stop_http.send(());
        if let Some(mut h) = http {
            // Downloads in flight get as long as streams got; a client that keeps a response
            // open longer must not keep the process alive.
            match tokio::time::timeout(drain_timeout.max(super::CLOSE_GRACE), &mut h).await {
                Ok(r) => r?.map_err(ServeError::Http)?,
                Err(_) => {
                    tracing::warn!("REST responses still open after the drain: closing anyway");
                    h.abort();
                }
            }
        }
        grpc.map_err(ServeError::Grpc)
    }

    /// Serves on a background task until `RunningServer::stop`.
    pub fn spawn(self, manager: Arc<SessionManager>, drain_timeout: Duration) -> RunningServer {
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let (grpc_addr, http_addr) = (self.grpc_addr, self.http_addr);
        let task = tokio::spawn(self.serve(
            manager,
            async {
                let _ = stopped.await;
            },
            drain_timeout,
        ));
        RunningServer {
            grpc_addr,
            http_addr,
            stop,
            task,
        }
    }
}

/// gRPC and REST on one listener: the REST router with the gRPC services routed in by name.
async fn serve_shared(
    manager: Arc<SessionManager>,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    drain_timeout: Duration,
) -> Result<(), ServeError> {
    let base = tonic::service::Routes::from(rest::router(manager.clone()));
    let (routes, reporter) = grpc_routes(&manager, base).await;
    let app = super::grpc_app(routes);
    let (drain, finished) = drain_on(manager.clone(), reporter, shutdown, drain_timeout);
    let idle = spawn_housekeeping(manager.clone());
    let serve = super::conn::serve(
        listener,
        app,
        super::conn::Protocols::Http1And2,
        manager.config().connections,
        manager.metrics().clone(),
        drain,
    );
    let result = tokio::select! {
        r = serve => r.map_err(ServeError::Http),
        _ = close_grace(finished) => Ok(()),
    };
    idle.abort();
    result
}

/// A server on a background task (`Listeners::spawn`).
pub struct RunningServer {
    pub grpc_addr: SocketAddr,
    pub http_addr: Option<SocketAddr>,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl RunningServer {
    /// `http://` URL of the gRPC listener.
    pub fn grpc_url(&self) -> String {
        format!("http://{}", self.grpc_addr)
    }

    /// `http://` URL of REST, if on.
    pub fn http_url(&self) -> Option<String> {
        self.http_addr.map(|a| format!("http://{a}"))
    }

    /// Drains (every session finished) and waits for the server to return.
    pub async fn stop(self) -> Result<(), ServeError> {
        let _ = self.stop.send(());
        self.task.await?
    }
}

/// Resolves on Ctrl-C or SIGTERM: when a server started from the command line should stop.
pub async fn stop_signal() {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn http_listen_parses_addresses_and_same() {
        assert_eq!("same".parse(), Ok(HttpListen::SameAsGrpc));
        assert_eq!(
            "127.0.0.1:8080".parse(),
            Ok(HttpListen::Addr("127.0.0.1:8080".parse().unwrap()))
        );
        let e = "localhost".parse::<HttpListen>().unwrap_err();
        assert!(e.contains("`same`"), "{e}");
    }
}
