// Shared by trainer/build.rs and dynamics/build.rs (include!d, so no inner doc comments).
// Link settings that torch-sys leaves to its users: an rpath to libtorch so that test and
// binary targets load `libtorch_cpu.so` without `LD_LIBRARY_PATH`, and, for a CUDA build
// (`TCH_FORCE_CUDA=1`), forcing `libtorch_cuda.so` into the binary, which `--as-needed` would
// otherwise drop because no symbol of it is referenced directly.

fn link_libtorch() {
    println!("cargo:rerun-if-env-changed=TCH_FORCE_CUDA");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // torch-sys has `links = "tch"` and prints `cargo:libtorch_lib=<dir>`.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    // The no-deps PyPI install lacks cuBLAS, cuDNN, NCCL…: libtorch_cuda's own references to
    // them are resolved at run time on a GPU node, not at link time here.
    println!("cargo:rustc-link-arg=-Wl,--allow-shlib-undefined");
    let cuda = std::env::var("TCH_FORCE_CUDA").is_ok_and(|v| !v.is_empty() && v != "0");
    if cuda {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
