//! Compiles `proto/awet.proto` with protox (pure Rust, no system `protoc`) and tonic.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/awet.proto");
    let fds = protox::compile(["proto/awet.proto"], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let bytes = prost::Message::encode_to_vec(&fds);
    std::fs::write(out.join("awet_descriptor.bin"), bytes)?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
