//! The `mcrl` binary links libtorch when built with the `torch` feature; it needs the same link
//! settings as the trainer's own targets (rpath to libtorch, CUDA forcing), so it shares them.

include!("trainer/link_libtorch.rs");
