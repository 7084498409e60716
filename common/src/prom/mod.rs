//! Prometheus metrics of the learner and the actors: what clusters scrape (Kubernetes
//! and Slurm sites run Prometheus), beside the run's own files.
//!
//! - [`text`]: the text exposition format (version 0.0.4) written by hand, so that each
//!   process renders its metrics from the counters it already keeps at the moment of a
//!   scrape, with no registry in between; [`Histogram`] and [`CodeCounts`], the two
//!   kinds of bookkeeping that exist only for metrics.
//! - [`http`]: the endpoint, `GET /metrics` on a thread and runtime of its own, bounded
//!   in connections, request size and time, so that no client of it can slow or stop
//!   the gRPC service beside it.

pub mod http;
pub mod text;

pub use self::http::{MetricsServer, ServeLimits};
pub use self::text::{code_name, CodeCounts, Exposition, Histogram};
