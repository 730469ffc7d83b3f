//! Link settings that torch-sys leaves to its users (an rpath to libtorch so that test and
//! binary targets load `libtorch_cpu.so` without `LD_LIBRARY_PATH`; for a CUDA build,
//! `TCH_FORCE_CUDA=1`, `libtorch_cuda.so` forced into the binary), and the C++ shim over
//! libtorch's c10d (`src/dist/c10d_shim.cpp`), compiled against the same libtorch headers as
//! torch-sys compiles its own C++ API, with torch-sys's flags.

include!("link_libtorch.rs");

fn main() {
    link_libtorch();
    compile_c10d_shim();
}

fn compile_c10d_shim() {
    println!("cargo:rerun-if-changed=src/dist/c10d_shim.cpp");
    println!("cargo:rerun-if-changed=src/dist/gloo_decls");
    // torch-sys (`links = "tch"`) prints `cargo:libtorch_lib=<libtorch>/lib`.
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        panic!("torch-sys did not say where libtorch is (DEP_TCH_LIBTORCH_LIB); set LIBTORCH");
    };
    let root = std::path::Path::new(&lib)
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let include = root.join("include");
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    let mut build = cc::Build::new();
    // The NCCL backend: ProcessGroupNCCL.hpp needs NCCL's and the CUDA toolkit's headers,
    // which the libtorch wheel lacks; scripts/nccl-headers.sh fetches them from PyPI and prints
    // the MCRL_NCCL_INCLUDE to export (with TCH_FORCE_CUDA=1: libtorch_cuda holds the class).
    println!("cargo:rerun-if-env-changed=MCRL_NCCL_INCLUDE");
    if let Some(dirs) = std::env::var_os("MCRL_NCCL_INCLUDE").filter(|d| !d.is_empty()) {
        for dir in std::env::split_paths(&dirs) {
            build.include(dir);
        }
        build
            .define("MCRL_WITH_NCCL", None)
            .define("USE_C10D_NCCL", None)
            .define("USE_CUDA", None);
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
        println!("cargo:rustc-link-lib=dylib=c10_cuda");
    }
    build
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include("src/dist/gloo_decls")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .define("USE_C10D_GLOO", None)
        .file("src/dist/c10d_shim.cpp")
        .compile("mcrl_c10d");
}
