//! The `mcrl` command line: one binary for every job — `synth` makes logs, `ingest` turns logs
//! into the store, `sql` explores it (in process, or on a Ballista cluster that `cluster` runs),
//! `train`/`embed`/`eval` learn and measure embeddings, `dynamics` predicts the vehicle's
//! motion (the paper's Task 2), and `serve` answers retrieval and SQL over HTTP.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
#[derive(Parser)]
#[command(name = "mcrl", version, about, long_about, verbatim_doc_comment)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log level for diagnostics on stderr (error, warn, info, debug, trace); RUST_LOG also works.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
}

#[derive(Subcommand)]
enum Command {
    Ingest(commands::ingest::IngestArgs),
    Sql(commands::sql::SqlArgs),
    Cluster(commands::cluster::ClusterArgs),
    Synth(commands::synth::SynthArgs),
    Train(commands::train::TrainArgs),
    Embed(commands::train::EmbedArgs),
    Eval(commands::train::EvalArgs),
    Dynamics(commands::dynamics::DynamicsArgs),
    Serve(commands::serve::ServeArgs),
    /// Benchmarks that print a ratio against a baseline measured in the same run.
    Bench(commands::bench::BenchArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cli.log));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Ingest(args) => commands::ingest::run(args),
        Command::Sql(args) => commands::sql::run(args),
        Command::Cluster(args) => commands::cluster::run(args),
        Command::Synth(args) => commands::synth::run(args),
        Command::Train(args) => commands::train::run_train(args),
        Command::Embed(args) => commands::train::run_embed(args),
        Command::Eval(args) => commands::train::run_eval(args),
        Command::Dynamics(args) => commands::dynamics::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Bench(args) => commands::bench::run(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
