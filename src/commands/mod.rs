//! One module per subcommand: argument parsing (clap) and output; the work lives in the crates.

pub mod bench;
pub mod cluster;
pub mod dynamics;
pub mod ingest;
pub mod remote;
pub mod serve;
pub mod sql;
pub mod synth;
pub mod train;

/// A byte progress bar on stderr, hidden when stderr is not a terminal or when `quiet`.
pub fn byte_progress(total: u64, quiet: bool, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if quiet || !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    let style = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {wide_bar} {bytes}/{total_bytes} {binary_bytes_per_sec} ETA {eta}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_prefix(what.to_string());
    bar
}
