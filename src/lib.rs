//! The `mcrl` command line as a library, behind two thin binaries: `mcrl` (`src/main.rs`), which
//! never links libtorch and so starts at once, and `mcrl-train` (`src/bin/mcrl-train.rs`, the
//! `torch` feature), which `mcrl` execs for the commands that need libtorch ([`route`]).
//!
//! One [`Cli`] parses both (`mcrl-train` adds its libtorch commands to it), and every command is
//! compiled once: `synth` makes logs, `ingest` turns logs into the store, `sql` explores it (in
//! process, or on a Ballista cluster that `cluster` runs), `verify` checks it, `serve` answers
//! retrieval and SQL over HTTP, here; `train`/`embed`/`eval` learn and measure embeddings and
//! `dynamics` predicts the vehicle's motion (the paper's Task 2), in `mcrl-train`.
//!
//! To add a subcommand: one file in `src/commands/` and one variant of `commands::Command`; for
//! one that needs libtorch, a variant of `mcrl-train`'s `LibtorchCommand` and a line of the
//! `commands::torch::TORCH_COMMANDS` table instead.

pub mod commands;
mod route;

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser};

/// Streaming dataset preparation and feature store for multimodal off-road driving logs.
///
/// A typical session:
///
///   mcrl synth --out logs/ --logs 8 --seconds 120
///
///   mcrl ingest logs/ --store store/
///
///   mcrl sql "SELECT split, count(*) FROM triplets GROUP BY split" --store store/
///
///   mcrl train --store store/ --model-id m1 --vision swin-micro
///
///   mcrl eval retrieval --store store/ --model-id m1
///
///   mcrl serve --store store/
///
///   mcrl verify --store store/ --repair      # check every file; re-ingest or quarantine damage
///
/// `mcrl COMMAND --help` explains each command.
// `bin_name`: `mcrl-train` is run as `mcrl` (exec'd by it), so its usage lines say `mcrl` too.
#[derive(Parser)]
#[command(
    name = "mcrl",
    bin_name = "mcrl",
    version,
    about,
    long_about,
    verbatim_doc_comment
)]
pub struct Cli {
    #[command(subcommand)]
    command: commands::Command,
    /// Log level for diagnostics on stderr (error, warn, info, debug, trace); RUST_LOG also works.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
}

/// The `mcrl` binary: hands the libtorch commands to `mcrl-train` before parsing anything (their
/// arguments are its to check), and runs every other command in this process.
pub fn mcrl_main() -> ExitCode {
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if let Some(command) = route::routed(&args) {
        return route::exec(&args, command);
    }
    let matches = route::with_torch_commands(Cli::command()).get_matches_from(&args);
    Cli::run_matches(&matches)
}

impl Cli {
    /// Runs the command of `matches`, which [`Cli::command`] (or a command built on it) parsed.
    pub fn run_matches(matches: &clap::ArgMatches) -> ExitCode {
        let cli = match Cli::from_arg_matches(matches) {
            Ok(cli) => cli,
            Err(e) => e.exit(),
        };
        commands::init_logging(&cli.log);
        commands::exit_code(cli.command.run())
    }
}
