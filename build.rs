//! Compiles `proto/` with protox (pure Rust, no system `protoc`) and prost, and keeps the
//! encoded `FileDescriptorSet` (`$OUT_DIR/tracker_descriptor_set.bin`), which recordings and
//! the Foxglove server hand to readers that decode the messages without this crate.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/tracker/v1/tracker.proto";
    println!("cargo:rerun-if-changed={proto}");
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_imports(true).include_source_info(false);
    compiler.open_file(proto)?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("tracker_descriptor_set.bin"),
        compiler.encode_file_descriptor_set(),
    )?;
    prost_build::Config::new().compile_fds(compiler.file_descriptor_set())?;
    Ok(())
}
