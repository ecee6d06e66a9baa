//! Compiles `proto/` with a vendored protoc, so a fresh machine needs no
//! system install.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: build scripts are single-threaded; nothing else reads the env
    unsafe { std::env::set_var("PROTOC", protoc) };
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("placemap_descriptor.bin"))
        .compile_protos(&["proto/placemap.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto/placemap.proto");
    Ok(())
}
