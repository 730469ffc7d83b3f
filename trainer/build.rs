//! Link settings that torch-sys leaves to its users: an rpath to libtorch so that test and
//! binary targets load `libtorch_cpu.so` without `LD_LIBRARY_PATH`, and, for a CUDA build
//! (`TCH_FORCE_CUDA=1`), forcing `libtorch_cuda.so` into the binary, which `--as-needed` would
//! otherwise drop because no symbol of it is referenced directly.

include!("link_libtorch.rs");
