//! The generated gRPC types of `proto/iqrl/v1/learner.proto` (package `iqrl.v1`):
//! messages, the `Learner` client and server, and the protocol version they speak.

#![allow(missing_docs, clippy::all, clippy::pedantic)]

/// Protocol `iqrl.v1`.
pub mod v1 {
    tonic::include_proto!("iqrl.v1");
}

pub use v1::*;

/// The protocol version a learner speaks and an actor must state when it registers
/// (2: actor secrets, see the proto's header).
pub const PROTOCOL_VERSION: u32 = 2;

/// Largest message either side accepts or sends: dog-size weights (a few MiB of
/// safetensors at latent 1024) and chunks of many K-env steps fit with room to spare.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;
