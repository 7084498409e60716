//! Generates the gRPC types of `proto/iqrl/v1/*.proto` (messages, client and server)
//! with tonic-prost-build, using the vendored `protoc` so no system protoc is needed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: build scripts are single-threaded; prost-build reads PROTOC from the env.
    unsafe { std::env::set_var("PROTOC", protoc) };
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../proto");
    let file = root.join("iqrl/v1/learner.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    tonic_prost_build::configure()
        .bytes(".iqrl.v1.WeightsUpdate.safetensors")
        .compile_protos(&[file], &[root])?;
    Ok(())
}
