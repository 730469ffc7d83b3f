//! Link settings of `mcrl-train` (the only binary that links libtorch): an rpath to libtorch so
//! that it loads `libtorch_cpu.so` without `LD_LIBRARY_PATH`, and, for a CUDA build
//! (`TCH_FORCE_CUDA=1`), forcing `libtorch_cuda.so` in, which `--as-needed` would otherwise drop
//! because no symbol of it is referenced directly. `mcrl` gets none of them: it must not load
//! libtorch at all.

fn main() {
    println!("cargo:rerun-if-env-changed=TCH_FORCE_CUDA");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // torch-sys has `links = "tch"` and prints `cargo:libtorch_lib=<dir>` (only with `torch`).
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    let arg = |a: &str| println!("cargo:rustc-link-arg-bin=mcrl-train={a}");
    arg(&format!("-Wl,-rpath,{lib}"));
    // The no-deps PyPI install lacks cuBLAS, cuDNN, NCCL…: libtorch_cuda's own references to
    // them are resolved at run time on a GPU node, not at link time here.
    arg("-Wl,--allow-shlib-undefined");
    let cuda = std::env::var("TCH_FORCE_CUDA").is_ok_and(|v| !v.is_empty() && v != "0");
    if cuda {
        arg("-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
