//! The streaming service: gRPC sessions (`geogs.v1.Reconstruction`, with `grpc.health.v1` and
//! reflection), the REST endpoints beside them (`rest`), one pipeline worker per session on the
//! shared GPU, and the Rust client behind `geogs stream`. Knows pipelines only through `slam`'s public API, nothing of kernels.

pub mod auth;
pub mod client;
pub mod conn;
pub mod frames;
pub mod grpc;
pub mod metrics;
pub mod problem;
pub mod recorder;
pub mod recovery;
pub mod replay;
pub mod rest;
pub mod server;
pub mod session;
pub mod status;
pub mod throttle;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

pub use session::{ServiceConfig, SessionManager};

/// Generated from `proto/geogs/v1/geogs.proto` by build.rs.
pub mod proto {
    tonic::include_proto!("geogs.v1");

    /// Foxglove's message schemas, for the MCAP session logs.
    pub mod foxglove {
        tonic::include_proto!("foxglove");
    }

    /// The encoded file descriptor set of `geogs.proto` (for reflection and MCAP schemas).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/geogs_descriptor.bin"));
}

/// How long `geogs serve` lets open streams finish after SIGTERM/Ctrl-C before ending them
/// with UNAVAILABLE (`--drain-timeout-s`): long enough for a client to send its last frames,
/// short of Kubernetes' default 30 s grace period, which must also cover finishing sessions.
pub const DEFAULT_DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// After the sessions are finished, connections get this long to close before the server
/// returns regardless (a client that ignores GOAWAY must not keep the process alive).
pub(crate) const CLOSE_GRACE: Duration = Duration::from_secs(2);

/// Serves the gRPC API on `listener` (through [`conn::serve`], under the server's connection
/// limits) until `shutdown` resolves; then drains: health turns NOT_SERVING and new sessions
/// and streams are refused (UNAVAILABLE) at once, open streams get `drain_timeout` to end,
/// then are ended with UNAVAILABLE, every session is finished and the function returns.
pub async fn serve_grpc(
    manager: Arc<SessionManager>,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    drain_timeout: Duration,
) -> std::io::Result<()> {
    let (routes, reporter) = grpc_routes(&manager, tonic::service::Routes::default()).await;
    let (drain, finished) = drain_on(manager.clone(), reporter, shutdown, drain_timeout);
    let idle = spawn_housekeeping(manager.clone());
    let serve = conn::serve(
        listener,
        grpc_app(routes),
        conn::Protocols::Http2,
        manager.config().connections,
        manager.metrics().clone(),
        drain,
    );
    let result = tokio::select! {
        r = serve => r,
        _ = close_grace(finished) => Ok(()),
    };
    idle.abort();
    result
}

/// `base` with the gRPC services over `manager` added (the API, `grpc.health.v1`,
/// reflection), and the health reporter a drain turns NOT_SERVING.
pub(crate) async fn grpc_routes(
    manager: &Arc<SessionManager>,
    base: tonic::service::Routes,
) -> (tonic::service::Routes, tonic_health::server::HealthReporter) {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<ApiServer>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("the embedded descriptor set is valid");
    let max = manager.config().max_frame_bytes + 4096;
    let api = ApiServer::new(grpc::ReconstructionService::new(manager.clone()))
        .max_decoding_message_size(max);
    let api = auth::GrpcEdge::new(api, manager.clone());
    let routes = base
        .add_service(health)
        .add_service(reflection)
        .add_service(api);
    (routes, reporter)
}

type ApiServer = proto::reconstruction_server::ReconstructionServer<grpc::ReconstructionService>;

/// `routes` as the router a listener serves. A message over the decoding limit is
/// RESOURCE_EXHAUSTED on every call, as gRPC itself reports it: tonic answers unary calls
/// with OUT_OF_RANGE before any handler runs, which is rewritten here (frame streams map it
/// themselves, see `grpc::receive_frame`).
pub(crate) fn grpc_app(routes: tonic::service::Routes) -> axum::Router {
    routes
        .into_axum_router()
        .layer(axum::middleware::map_response(too_large_is_exhausted))
}

async fn too_large_is_exhausted(mut r: axum::response::Response) -> axum::response::Response {
    let h = r.headers();
    let too_large = h.get("grpc-status").is_some_and(|v| v == "11")
        && h.get("grpc-message")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|m| {
                m.contains("decoded%20message%20length%20too%20large")
                    || m.contains("decoded message length too large")
            });
    if too_large {
        r.headers_mut()
            .insert("grpc-status", axum::http::HeaderValue::from_static("8"));
    }
    r
}

/// Closes idle sessions every 5 s and prunes retained folders hourly, until aborted.
pub(crate) fn spawn_housekeeping(manager: Arc<SessionManager>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        for n in 0u64.. {
            tick.tick().await;
            manager.close_idle().await;
            // Folder retention hourly (the first tick is at start).
            if n % 720 == 0 {
                let m = manager.clone();
                let _ = tokio::task::spawn_blocking(move || m.prune_retained()).await;
            }
        }
    })
}

/// The future a server's graceful shutdown waits on: after `shutdown`, refuse new work, give
/// open streams `drain_timeout`, finish every session. The receiver fires once that is done.
pub(crate) fn drain_on(
    manager: Arc<SessionManager>,
    reporter: tonic_health::server::HealthReporter,
    shutdown: impl Future<Output = ()> + Send + 'static,
    drain_timeout: Duration,
) -> (
    impl Future<Output = ()> + Send + 'static,
    tokio::sync::oneshot::Receiver<()>,
) {
    let (finished_tx, finished_rx) = tokio::sync::oneshot::channel::<()>();
    let drain = async move {
        shutdown.await;
        manager.begin_drain();
        reporter.set_not_serving::<ApiServer>().await;
        let deadline = tokio::time::Instant::now() + drain_timeout;
        while manager.active_streams() > 0 && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        if manager.active_streams() > 0 {
            tracing::warn!(
                streams = manager.active_streams(),
                "drain deadline passed: ending open streams with UNAVAILABLE"
            );
        }
        // Sessions finish until the drain deadline; then their optimisation is cut short
        // and they finish as they stand, so the process exits within the documented time.
        let cut_at_deadline = async {
            tokio::time::sleep_until(deadline).await;
            manager.cut_all_short();
            std::future::pending::<()>().await
        };
        tokio::select! {
            () = manager.shutdown() => {}
            () = cut_at_deadline => unreachable!("pending"),
        }
        let _ = finished_tx.send(());
    };
    (drain, finished_rx)
}

/// Resolves `CLOSE_GRACE` after the sessions finished (never if the drain did not run): the
/// server returns then even if a client keeps its connection open.
pub(crate) async fn close_grace(finished: tokio::sync::oneshot::Receiver<()>) {
    match finished.await {
        Ok(()) => {
            tokio::time::sleep(CLOSE_GRACE).await;
            tracing::warn!("connections still open after the sessions finished: closing anyway");
        }
        Err(_) => std::future::pending().await,
    }
}

/// Binds `addr` (port 0 picks a free one) and returns the listener with its address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let l = tokio::net::TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}
