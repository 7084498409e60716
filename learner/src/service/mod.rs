//! The gRPC learner service (`iqrl.v1.Learner`, `proto/iqrl/v1/learner.proto`) and the
//! thread behind it.
//!
//! - [`core`]: the learner thread, sole owner of replay, agent and counters; dedupes
//!   chunks by sequence number, runs the rate limiter, publishes weights, checkpoints.
//! - [`grpc`]: the handlers (register, ingest, weights, evaluation reports).
//! - [`validate`]: what is refused, with which status, naming which field.
//! - [`backend`]: the [`core::Backend`] over the real agent and replay buffer.
//!
//! [`serve`] puts the handlers, the standard `grpc.health.v1` service, the bearer-token
//! check and TLS on a bound listener until a shutdown future resolves.

pub mod backend;
pub mod core;
pub mod grpc;
pub mod validate;

use std::future::Future;
use std::sync::Arc;

use iqrl_common::proto::learner_server::LearnerServer;
use iqrl_common::proto::MAX_MESSAGE_BYTES;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};

pub use self::grpc::LearnerService;

/// Transport security of the service.
#[derive(Debug, Clone, Default)]
pub struct Security {
    /// Every RPC must carry `authorization: Bearer <token>`.
    pub token: Option<String>,
    /// PEM certificate chain and private key: serve TLS (rustls).
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
}

/// The bearer-token check every learner RPC passes first. The standard health service
/// is exempt: it tells only whether the learner is serving, and Kubernetes' native gRPC
/// probe can send no metadata (deploy/k8s/base/learner-statefulset.yaml).
#[derive(Clone)]
pub struct TokenCheck {
    expected: Option<Arc<Vec<u8>>>,
}

impl TokenCheck {
    /// Checks for `token`, or lets everything through when `None`.
    pub fn new(token: Option<&str>) -> Self {
        Self { expected: token.map(|t| Arc::new(format!("Bearer {t}").into_bytes())) }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(req) };
        let got = req.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        if constant_time_eq(got, expected) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(
                "authorization: missing or wrong bearer token; pass the learner's --token-file",
            ))
        }
    }
}

/// Compares without an early exit, so the time taken does not tell how many leading
/// bytes of a guess were right (only the length may leak, which the token's fixed
/// format gives away anyway).
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

/// Serves `service` and the health service on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    service: LearnerService,
    security: &Security,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let check = TokenCheck::new(security.token.as_deref());
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<LearnerService>>().await;
    let learner = LearnerServer::new(service)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut builder = Server::builder()
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(10)))
        .tcp_nodelay(true);
    if let Some((cert, key)) = &security.tls {
        builder =
            builder.tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))?;
    }
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
    builder
        .add_service(health_service)
        .add_service(InterceptedService::new(learner, check))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    #[test]
    fn token_check() {
        let mut c = TokenCheck::new(Some("s3cret"));
        let mut req = Request::new(());
        req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
        assert!(c.call(req).is_ok());
        let mut req = Request::new(());
        req.metadata_mut().insert("authorization", "Bearer s3creT".parse().unwrap());
        assert_eq!(c.call(req).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert_eq!(c.call(Request::new(())).unwrap_err().code(), tonic::Code::Unauthenticated);
        assert!(TokenCheck::new(None).call(Request::new(())).is_ok());
    }
}
