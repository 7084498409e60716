//! The gRPC client of the learner service, as an actor uses it: [`connect`] and
//! [`hello`] for one-off calls, and a [`Link`] that runs on a small tokio runtime of its
//! own beside the (blocking) environment loop and keeps
//!
//! - an **outbox** of transition chunks, each kept until the learner acknowledges its
//!   sequence number; the environment loop blocks when `window` chunks are pending
//!   (that is how the learner's rate limiter holds actors back);
//! - the **ingest session**: register, stream every pending chunk, drop acknowledged
//!   ones; on any transport failure it reconnects with capped exponential backoff,
//!   re-registers with its actor id and lowest pending sequence number, and resends
//!   what was not acknowledged (the learner drops what it already stored);
//! - the **weights subscription**: the newest weights and counters, reconnecting too.
//!
//! Refusals that retrying cannot fix (INVALID_ARGUMENT, FAILED_PRECONDITION,
//! UNAUTHENTICATED, PERMISSION_DENIED) stop the link and are reported by
//! [`Link::failure`]. Every call that must reach the learner retries through one loop,
//! [`retry::retry`].

mod link;
pub mod retry;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use iqrl_common::proto::learner_client::LearnerClient;
use iqrl_common::proto::{HelloReply, HelloRequest, MAX_MESSAGE_BYTES};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

pub use self::link::{Link, Weights};
pub use self::retry::{is_permanent, Backoff};
use crate::error::{ActorError, Result};

/// Where the learner is and how to talk to it.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// `http://127.0.0.1:50051`, or `https://...` with TLS.
    pub url: String,
    /// Bearer token sent with every RPC.
    pub token: Option<String>,
    /// PEM of the CA that signed the learner's certificate: use TLS.
    pub tls_ca: Option<Vec<u8>>,
    /// Name the learner's certificate is for (default: the URL's host).
    pub tls_domain: Option<String>,
    /// Give up when no connection succeeds for this long.
    pub give_up_after: Duration,
    /// Chunks that may wait unacknowledged before the environment loop blocks.
    pub window: usize,
    /// Fault injection for tests: tear the ingest session down after every this many
    /// acks read and resend all unacknowledged ones, ignoring what the learner says
    /// it has stored (so the learner's duplicate dropping is exercised).
    pub chaos_reconnect_every: Option<u64>,
    /// Set by a signal handler: blocking calls return instead of waiting on.
    pub interrupt: Arc<AtomicBool>,
}

/// Adds the bearer token to every request.
#[derive(Clone)]
pub struct AddToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for AddToken {
    fn call(&mut self, mut req: Request<()>) -> std::result::Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The generated client with the token interceptor.
pub type Client = LearnerClient<InterceptedService<Channel, AddToken>>;

/// Opens one connection (no retry).
pub async fn connect(o: &ClientOptions) -> Result<Client> {
    let net = |e: tonic::transport::Error| ActorError::Net(format!("{}: {e:?}", o.url));
    let mut ep = Endpoint::from_shared(o.url.clone())
        .map_err(|e| ActorError::Net(format!("learner URL `{}`: {e}", o.url)))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20));
    if let Some(ca) = &o.tls_ca {
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some(d) = &o.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep.tls_config(tls).map_err(net)?;
    }
    let channel = ep.connect().await.map_err(net)?;
    let token = match &o.token {
        Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| {
            ActorError::Net("the token has characters not allowed in a header".into())
        })?),
        None => None,
    };
    Ok(LearnerClient::with_interceptor(channel, AddToken(token))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES))
}

/// Asks the learner what it trains (retrying with backoff until `give_up_after`).
pub fn hello(o: &ClientOptions) -> Result<HelloReply> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| ActorError::Net(format!("tokio runtime: {e}")))?;
    rt.block_on(retry::retry(&o.url, o.give_up_after, &o.interrupt, || async {
        let mut c = connect(o).await?;
        Ok(c.hello(HelloRequest {}).await?.into_inner())
    }))
}
