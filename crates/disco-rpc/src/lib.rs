//! DiSCo's policy service protocol, `disco.serve.v1` (`proto/disco/serve/v1/policy.proto`):
//! the protobuf messages, the tonic stubs `disco serve` implements, and [`Client`], a
//! blocking client for a robot computer (Rust, or Python through the `disco` package).
//!
//! The crate needs no part of the method (no burn, no simulator): a robot-side program
//! depends on it alone.

mod client;

/// The messages and stubs generated from the `.proto` (committed; the `regenerate` feature
/// rewrites them).
pub mod v1 {
    include!("generated/disco.serve.v1.rs");
}

pub use client::{Client, ConnectOptions, Session};
pub use v1::*;

/// The protocol a server speaks, as [`PolicyInfo::protocol`] reports it.
pub const PROTOCOL: &str = "disco.serve.v1";

/// The metadata key of the bearer token (`authorization: Bearer <token>`).
pub const AUTHORIZATION: &str = "authorization";

#[cfg(test)]
mod tests {
    use sha2::{Digest, Sha256};

    /// The committed code names the digest of the .proto it was generated from: an edited
    /// .proto fails here until `cargo build -p disco-rpc --features regenerate` is run.
    #[test]
    fn the_generated_code_is_the_protos() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let proto = std::fs::read(dir.join("proto/disco/serve/v1/policy.proto")).unwrap();
        let digest: String = Sha256::digest(proto)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let generated = include_str!("generated/disco.serve.v1.rs");
        let first = generated.lines().next().unwrap();
        assert!(
            first.contains(&format!("sha256 {digest}")),
            "src/generated/disco.serve.v1.rs is not the code of the .proto ({digest}): run `cargo build -p disco-rpc --features regenerate`\n{first}"
        );
    }
}
