//! With the `regenerate` feature: compiles proto/disco/serve/v1/policy.proto into the messages
//! and the tonic client and server, and rewrites `src/generated/disco.serve.v1.rs` when they
//! differ from it. Without it (every ordinary build) it does nothing: the generated code is
//! committed, so a build compiles neither protox nor prost-build (a tenth of a clean build's
//! CPU time), and a test checks that the committed code is the .proto's.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=build.rs");
    #[cfg(feature = "regenerate")]
    regenerate()?;
    Ok(())
}

#[cfg(feature = "regenerate")]
fn regenerate() -> Result<(), Box<dyn std::error::Error>> {
    use sha2::{Digest, Sha256};

    let proto = "proto/disco/serve/v1/policy.proto";
    let committed = "src/generated/disco.serve.v1.rs";
    println!("cargo:rerun-if-changed={proto}");
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptors = protox::compile([proto], ["proto"])?;
    tonic_prost_build::configure()
        .out_dir(&out)
        .compile_fds(descriptors)?;
    let digest: String = Sha256::digest(std::fs::read(proto)?)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    let text = format!(
        "// From {proto}, sha256 {digest}: `cargo build -p disco-rpc --features regenerate` rewrites it.\n{}",
        std::fs::read_to_string(out.join("disco.serve.v1.rs"))?
    );
    if std::fs::read_to_string(committed).ok().as_deref() != Some(text.as_str()) {
        std::fs::write(committed, text)?;
        println!("cargo:warning=rewrote {committed} from {proto}");
    }
    Ok(())
}
