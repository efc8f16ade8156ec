//! Compiles `proto/geogs/v1/geogs.proto` and the Foxglove schemas under `proto/foxglove/` with
//! protox (a Rust protobuf compiler, so no `protoc` has to be installed), generates the prost
//! messages and the tonic service, and keeps the file descriptor set (with imports) for gRPC
//! reflection and as the MCAP log's protobuf schemas.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut files = vec!["proto/geogs/v1/geogs.proto".to_string()];
    for e in std::fs::read_dir("proto/foxglove")? {
        let p = e?.path();
        if p.extension().is_some_and(|x| x == "proto") {
            files.push(p.display().to_string());
        }
    }
    files.sort();
    println!("cargo:rerun-if-changed=proto");
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_imports(true);
    compiler.open_files(&files)?;
    let fds = compiler.file_descriptor_set();
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("geogs_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
