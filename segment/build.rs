//! The trainer's libtorch link settings (rpath to libtorch, CUDA forcing) for this crate's own
//! test targets, which link libtorch through tch.

include!("../trainer/link_libtorch.rs");

fn main() {
    link_libtorch();
}
