//! One module per subcommand: argument parsing (clap) and output; the work lives in the crates.
//! Compiled once, into the library both binaries link. The libtorch subcommands ([`torch`]
//! lists them) are `mcrl-train`'s own modules (`src/bin/mcrl-train.rs`): a library that named
//! libtorch's crates would link libtorch into `mcrl` as well.

use std::process::ExitCode;

use clap::Subcommand;

mod bench;
mod cluster;
mod ingest;
mod inspect;
pub mod remote;
// With libtorch, `serve` is `mcrl-train`'s (query encoders need libtorch), and this library
// must not even name the API crate, which then links libtorch.
#[cfg(not(feature = "torch"))]
mod serve;
mod sql;
mod synth;
pub mod torch;
mod verify;

/// The subcommands that do not need libtorch.
#[derive(Subcommand)]
pub(crate) enum Command {
    Ingest(ingest::IngestArgs),
    Inspect(inspect::InspectArgs),
    Sql(sql::SqlArgs),
    Cluster(cluster::ClusterArgs),
    Synth(synth::SynthArgs),
    #[cfg(not(feature = "torch"))]
    Serve(serve::ServeArgs),
    /// Benchmarks that print a ratio against a baseline measured in the same run.
    Bench(bench::BenchArgs),
    Verify(verify::VerifyArgs),
}

impl Command {
    /// Runs the command in this process.
    pub(crate) fn run(self) -> anyhow::Result<ExitCode> {
        match self {
            Command::Ingest(args) => ingest::run(args),
            Command::Inspect(args) => inspect::run(args),
            Command::Sql(args) => sql::run(args),
            Command::Cluster(args) => cluster::run(args),
            Command::Synth(args) => synth::run(args),
            #[cfg(not(feature = "torch"))]
            Command::Serve(args) => serve::run(args),
            Command::Bench(args) => bench::run(args),
            Command::Verify(args) => verify::run(args),
        }
    }
}

/// Logs on stderr at `level` (RUST_LOG wins when set).
pub fn init_logging(level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// Prints an error the way every command does and turns it into the exit code.
pub fn exit_code(result: anyhow::Result<ExitCode>) -> ExitCode {
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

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
