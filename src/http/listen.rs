//! The accept loop: hyper with a timer, so a client that never finishes
//! sending its request headers is cut off (axum's own `serve` has no timer,
//! and a half-sent request would hold its connection forever).

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;

/// How connections are served.
pub struct ConnectionLimits {
    /// A client that has not sent its request headers by then is cut off.
    pub header_read_timeout: Duration,
    /// The most connections open at once (`--max-connections`); one more is answered
    /// 503 and closed.
    pub max_connections: usize,
}

/// Serves `app` on `listener` until `shutdown` resolves, then lets open
/// connections finish their requests for at most `grace`.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnectionLimits,
    grace: Duration,
    shutdown: impl Future<Output = ()>,
) {
    let header_read_timeout = limits.header_read_timeout;
    let open = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(header_read_timeout);
    // HTTP/2 WebSockets need the CONNECT protocol.
    builder.http2().timer(TokioTimer::new()).enable_connect_protocol();
    let connections = GracefulShutdown::new();
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(error) => {
                    // Out of file descriptors and the like: wait instead of spinning.
                    tracing::warn!(%error, "accepting a connection failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let Ok(place) = open.clone().try_acquire_owned() else {
            metrics::counter!("seesay_connections_refused_total").increment(1);
            tokio::spawn(refuse(stream, limits.max_connections));
            continue;
        };
        metrics::gauge!("seesay_connections_open").increment(1.0);
        let service = TowerToHyperService::new(app.clone());
        let connection = builder
            .serve_connection_with_upgrades(TokioIo::new(stream), service)
            .into_owned();
        let connection = connections.watch(connection);
        tokio::spawn(async move {
            if let Err(error) = connection.await {
                tracing::debug!(%error, "connection ended with an error");
            }
            drop(place);
            metrics::gauge!("seesay_connections_open").decrement(1.0);
        });
    }
    drop(listener);
    if tokio::time::timeout(grace, connections.shutdown()).await.is_err() {
        tracing::warn!("connections still open after the grace period were closed");
    }
}

/// Answers a connection over `--max-connections` with a 503 problem and closes it,
/// without reading its request (at most a second spent on it).
async fn refuse(mut stream: TcpStream, max_connections: usize) {
    let body = format!(
        "{{\"type\":\"urn:seesay:problem:at-limit\",\"title\":\"Service Unavailable\",\"status\":503,\
         \"detail\":\"the service holds its limit of {max_connections} open connections (--max-connections); \
         retry later\"}}"
    );
    let answer = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\n\
         connection: close\r\ncontent-length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        stream.write_all(answer.as_bytes()).await?;
        stream.shutdown().await
    })
    .await;
}
