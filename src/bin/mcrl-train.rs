//! `mcrl-train`: the half of mcrl that links libtorch — `train`, `embed`, `eval`, `dynamics`, `segment`, and `serve`
//! with query encoders — plus every other command, so it is a complete mcrl on its own. Users
//! run `mcrl`, which execs this binary for the commands listed in `commands/torch.rs`; keeping
//! libtorch out of `mcrl` saves its start-up (≈0.3 s of static initialisers) for everything else.

#[path = "../commands/mod.rs"]
mod commands;
#[path = "../commands/dynamics.rs"]
mod dynamics;
#[path = "../commands/segment.rs"]
mod segment;
/// `serve` with query encoders (`mcrl` leaves it out when built with libtorch).
#[path = "../commands/serve.rs"]
mod serve;
#[path = "../commands/train_torch.rs"]
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use commands::torch::about;

/// Streaming dataset preparation and feature store for multimodal off-road driving logs
/// (the build with libtorch; run it as `mcrl`).
#[derive(Parser)]
#[command(name = "mcrl", bin_name = "mcrl", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log level for diagnostics on stderr (error, warn, info, debug, trace); RUST_LOG also works.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
}

/// Keep in step with `commands::torch::TORCH_COMMANDS` (the test below checks).
#[derive(Subcommand)]
enum Command {
    #[command(about = about("train"))]
    Train(train::TrainArgs),
    #[command(about = about("embed"))]
    Embed(train::EmbedArgs),
    #[command(about = about("eval"))]
    Eval(train::EvalArgs),
    #[command(about = about("dynamics"))]
    Dynamics(dynamics::DynamicsArgs),
    #[command(about = about("segment"))]
    Segment(segment::SegmentArgs),
    #[command(about = about("serve"))]
    Serve(serve::ServeArgs),
    #[command(flatten)]
    Other(commands::Command),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    commands::init_logging(&cli.log);
    if matches!(
        cli.command,
        Command::Train(_)
            | Command::Embed(_)
            | Command::Eval(_)
            | Command::Dynamics(_)
            | Command::Segment(_)
    ) {
        // Batch work whose every step peaks the same way; not `serve` (see the function).
        mcrl_trainer::keep_freed_tensor_memory();
    }
    commands::exit_code(match cli.command {
        Command::Train(args) => train::run_train(args),
        Command::Embed(args) => train::run_embed(args),
        Command::Eval(args) => train::run_eval(args),
        Command::Dynamics(args) => dynamics::run(args),
        Command::Segment(args) => segment::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Other(command) => command.run(),
    })
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    use super::*;

    #[test]
    fn the_torch_commands_table_lists_exactly_this_binarys_own_commands() {
        let cli = Cli::command();
        for command in commands::torch::TORCH_COMMANDS {
            let sub = cli.find_subcommand(command.name).unwrap_or_else(|| {
                panic!(
                    "TORCH_COMMANDS lists {}, which mcrl-train lacks",
                    command.name
                )
            });
            assert_eq!(
                sub.get_about().map(|a| a.to_string()).as_deref(),
                Some(command.about),
                "{}",
                command.name
            );
        }
        let light = <commands::Command as Subcommand>::augment_subcommands(clap::Command::new("x"));
        for sub in cli.get_subcommands() {
            let name = sub.get_name();
            let in_table = commands::torch::TORCH_COMMANDS
                .iter()
                .any(|c| c.name == name);
            let in_mcrl = light.find_subcommand(name).is_some();
            assert!(
                in_table || in_mcrl,
                "mcrl-train has `{name}`, which mcrl would not route to it: add it to TORCH_COMMANDS"
            );
        }
    }
}
