//! Compiles `proto/geogs/v1/geogs.proto` with protox (a Rust protobuf compiler, so no `protoc`
//! has to be installed) and generates the prost messages and tonic service from it. The file
//! descriptor set is kept for gRPC reflection and for the MCAP frame channel's schema.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/geogs/v1/geogs.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("geogs_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
