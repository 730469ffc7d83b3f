//! The `mcrl` command line: one command for every job — `synth` makes logs, `ingest` turns logs
//! into the store, `sql` explores it (in process, or on a Ballista cluster that `cluster` runs),
//! `train`/`embed`/`eval` learn and measure embeddings, `dynamics` predicts the vehicle's
//! motion (the paper's Task 2), and `serve` answers retrieval and SQL over HTTP.
//!
//! This binary does not link libtorch, so it starts at once; the commands that need it run in
//! `mcrl-train`, which this binary execs transparently (`route.rs`, `commands/torch.rs`).

mod commands;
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
#[derive(Parser)]
#[command(name = "mcrl", version, about, long_about, verbatim_doc_comment)]
struct Cli {
    #[command(subcommand)]
    command: commands::Command,
    /// Log level for diagnostics on stderr (error, warn, info, debug, trace); RUST_LOG also works.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
}

fn main() -> ExitCode {
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if let Some(command) = route::routed(&args) {
        return route::exec(&args, command);
    }
    let matches = route::with_torch_commands(Cli::command()).get_matches_from(&args);
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    commands::init_logging(&cli.log);
    commands::exit_code(cli.command.run())
}
