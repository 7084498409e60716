//! Generates the gRPC types of `proto/iqrl/v1/*.proto` (messages, client and server)
//! with tonic-prost-build, using the vendored `protoc` so no system protoc is needed,
//! and compiles the fused CPU kernels (`csrc/norm_mish.cpp`, see `src/fused.rs`, and
//! `csrc/fsq.cpp`, see `src/fsq.rs`) against the libtorch headers of the torch wheel that
//! `LIBTORCH` names (`.cargo/config.toml`).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    compile_kernels()?;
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

/// `csrc/*.cpp` as a static library, with the flags torch-sys builds its own C++ with.
/// Always optimised: a debug build's tests would otherwise time an -O0 kernel.
fn compile_kernels() -> Result<(), Box<dyn std::error::Error>> {
    let torch = std::path::PathBuf::from(std::env::var("LIBTORCH").map_err(|_| {
        "LIBTORCH is not set (.cargo/config.toml sets it; run scripts/setup first)"
    })?);
    let include = torch.join("include");
    if !include.join("ATen/ATen.h").exists() {
        return Err(
            format!("no libtorch headers under {} (run scripts/setup)", include.display()).into()
        );
    }
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    let sources = ["csrc/norm_mish.cpp", "csrc/fsq.cpp"];
    for f in sources.iter().chain(&["csrc/vec_math.h"]) {
        println!("cargo:rerun-if-changed={f}");
    }
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .files(sources)
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .std("c++17")
        .opt_level(3)
        .flag("-fopenmp-simd")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        // The libtorch headers warn under -Wall; the kernels themselves are small.
        .warnings(false)
        .compile("iqrl_kernels");
    println!("cargo:rustc-link-search=native={}", torch.join("lib").display());
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
    Ok(())
}
