//! DiSCo's policy service protocol, `disco.serve.v1` (`proto/disco/serve/v1/policy.proto`):
//! the protobuf messages, the tonic stubs `disco serve` implements, and [`Client`], a
//! blocking client for a robot computer (Rust, or Python through the `disco` package).
//!
//! The crate needs no part of the method (no burn, no simulator): a robot-side program
//! depends on it alone.

mod client;

/// The messages and stubs generated from the `.proto`.
pub mod v1 {
    tonic::include_proto!("disco.serve.v1");
}

pub use client::{Client, ConnectOptions, Session};
pub use v1::*;

/// The protocol a server speaks, as [`PolicyInfo::protocol`] reports it.
pub const PROTOCOL: &str = "disco.serve.v1";

/// The metadata key of the bearer token (`authorization: Bearer <token>`).
pub const AUTHORIZATION: &str = "authorization";
