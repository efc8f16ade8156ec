//! The streaming service: gRPC sessions (`geogs.v1.Reconstruction`, with `grpc.health.v1` and
//! reflection), the REST endpoints beside them (`rest`), one pipeline worker per session on the
//! shared GPU, and the Rust client behind `geogs stream`. Knows pipelines only through `slam`'s public API, nothing of kernels.

pub mod client;
pub mod grpc;
pub mod metrics;
pub mod problem;
pub mod recorder;
pub mod recovery;
pub mod replay;
pub mod rest;
pub mod session;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio_stream::wrappers::TcpListenerStream;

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
const CLOSE_GRACE: Duration = Duration::from_secs(2);

/// Serves the gRPC API on `listener` until `shutdown` resolves; then drains: health turns
/// NOT_SERVING and new sessions and streams are refused (UNAVAILABLE) at once, open streams get
/// `drain_timeout` to end, then are ended with UNAVAILABLE, every session is finished and the
/// function returns.
pub async fn serve_grpc(
    manager: Arc<SessionManager>,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    drain_timeout: Duration,
) -> Result<(), tonic::transport::Error> {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_serving::<proto::reconstruction_server::ReconstructionServer<grpc::ReconstructionService>>()
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("the embedded descriptor set is valid");
    let max = manager.config().max_frame_bytes + 4096;
    let api = proto::reconstruction_server::ReconstructionServer::new(
        grpc::ReconstructionService::new(manager.clone()),
    )
    .max_decoding_message_size(max);

    // Idle sessions are closed in the background.
    let idle = {
        let m = manager.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(5));
            for n in 0u64.. {
                tick.tick().await;
                m.close_idle().await;
                // Folder retention hourly (the first tick is at start).
                if n % 720 == 0 {
                    let m = m.clone();
                    let _ = tokio::task::spawn_blocking(move || m.prune_retained()).await;
                }
            }
        })
    };
    let (finished_tx, finished_rx) = tokio::sync::oneshot::channel::<()>();
    let drain = {
        let m = manager.clone();
        async move {
            shutdown.await;
            m.begin_drain();
            reporter
                .set_not_serving::<proto::reconstruction_server::ReconstructionServer<grpc::ReconstructionService>>()
                .await;
            let deadline = tokio::time::Instant::now() + drain_timeout;
            while m.active_streams() > 0 && tokio::time::Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            if m.active_streams() > 0 {
                tracing::warn!(
                    streams = m.active_streams(),
                    "drain deadline passed: ending open streams with UNAVAILABLE"
                );
            }
            m.shutdown().await;
            let _ = finished_tx.send(());
        }
    };
    let serve = tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection)
        .add_service(api)
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), drain);
    let forced = async {
        match finished_rx.await {
            Ok(()) => tokio::time::sleep(CLOSE_GRACE).await,
            Err(_) => std::future::pending().await,
        }
    };
    let result = tokio::select! {
        r = serve => r,
        _ = forced => {
            tracing::warn!("connections still open after the sessions finished: closing anyway");
            Ok(())
        }
    };
    idle.abort();
    result
}

/// Binds `addr` (port 0 picks a free one) and returns the listener with its address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let l = tokio::net::TcpListener::bind(addr).await?;
    let a = l.local_addr()?;
    Ok((l, a))
}
