//! Compiles `proto/sdpgd.proto` with protox (pure Rust, no system `protoc`) and writes the
//! file descriptor set used by gRPC reflection.
use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/sdpgd.proto");
    let fds = protox::compile(["proto/sdpgd.proto"], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("sdpgd_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
