//! `mcrl`: every command of the library's [`mcrl::Cli`]. This binary does not link libtorch,
//! so it starts at once; the commands that need it run in `mcrl-train`, which it execs
//! transparently (`src/route.rs`).

fn main() -> std::process::ExitCode {
    mcrl::mcrl_main()
}
