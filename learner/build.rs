//! Compiles `csrc/torch_ext.cpp` (libtorch operations tch does not wrap) against the same
//! libtorch that tch links (`LIBTORCH`, set by `.cargo/config.toml` to the venv's torch
//! wheel). CUDA parts (graphs, memory statistics) are compiled in when that libtorch has
//! CUDA and the CUDA runtime headers are found (the wheel's `nvidia/*/include`, or
//! `CUDA_HOME`), and announced to the crate as `cfg(iqrl_cuda)`.

use std::path::{Path, PathBuf};

fn libtorch_dir() -> PathBuf {
    if let Ok(dir) = std::env::var("LIBTORCH") {
        return PathBuf::from(dir);
    }
    panic!(
        "LIBTORCH is not set: it should point at a libtorch (the torch wheel's `torch` \
         directory). `.cargo/config.toml` sets it to .venv's torch; run scripts/setup first."
    );
}

/// The directory holding `cuda_runtime_api.h`, if any.
fn cuda_include(libtorch: &Path) -> Option<PathBuf> {
    let site = libtorch.parent()?.join("nvidia");
    let mut candidates = vec![site.join("cu13/include"), site.join("cuda_runtime/include")];
    if let Ok(home) = std::env::var("CUDA_HOME") {
        candidates.push(PathBuf::from(home).join("include"));
    }
    candidates.push(PathBuf::from("/usr/local/cuda/include"));
    // The wheel's headers include crt/ (pip package nvidia-cuda-crt, in requirements.txt).
    candidates
        .into_iter()
        .find(|d| d.join("cuda_runtime_api.h").exists() && d.join("crt/host_config.h").exists())
}

fn main() {
    println!("cargo:rerun-if-changed=csrc/torch_ext.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=CUDA_HOME");
    println!("cargo::rustc-check-cfg=cfg(iqrl_cuda)");
    let torch = libtorch_dir();
    let lib = torch.join("lib");
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(torch.join("include"))
        .include(torch.join("include/torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag("-D_GLIBCXX_USE_CXX11_ABI=1")
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .file("csrc/torch_ext.cpp");
    let has_cuda_lib = lib.join("libtorch_cuda.so").exists() && lib.join("libc10_cuda.so").exists();
    let cuda = if has_cuda_lib { cuda_include(&torch) } else { None };
    match &cuda {
        Some(inc) => {
            build.include(inc).define("IQRL_CUDA", None);
        }
        None if has_cuda_lib => println!(
            "cargo:warning=libtorch has CUDA but no CUDA runtime headers (with crt/) were found \
             (run scripts/setup, or set CUDA_HOME): building without CUDA graphs"
        ),
        None => {}
    }
    build.compile("iqrl_torch_ext");
    println!("cargo:rustc-link-search=native={}", lib.display());
    if cuda.is_some() {
        println!("cargo:rustc-cfg=iqrl_cuda");
        println!("cargo:rustc-link-lib=dylib=c10_cuda");
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
    }
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}
