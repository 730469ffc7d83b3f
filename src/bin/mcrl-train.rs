//! `mcrl-train`: the build of mcrl that links libtorch — `train`, `embed`, `eval`, `dynamics`,
//! `segment`, and `serve` with query encoders — plus every other command of the library's [`mcrl::Cli`], so it
//! is a complete mcrl on its own. Users run `mcrl`, which execs this binary for the commands
//! listed in `commands/torch.rs`; keeping libtorch out of `mcrl` saves its start-up (≈0.3 s of
//! static initialisers) for everything else.
//!
//! The libtorch commands are this binary's own modules, compiled here only: the library must not
//! name libtorch's crates, or `mcrl` would link libtorch too. Their files stay in `src/commands/`
//! beside the others.

#[path = "../commands/dynamics.rs"]
mod dynamics;
#[path = "../commands/segment.rs"]
mod segment;
/// `serve` with query encoders (the library leaves it out when built with libtorch).
#[path = "../commands/serve.rs"]
mod serve;
#[path = "../commands/train_torch.rs"]
mod train;

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Subcommand};
// The modules above name `crate::commands::remote`, the library's.
use mcrl::commands::{self, torch::about};

/// The libtorch subcommands. Keep in step with `commands::torch::TORCH_COMMANDS` (the test
/// below checks).
#[derive(Subcommand)]
enum LibtorchCommand {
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
}

impl LibtorchCommand {
    fn run(self) -> anyhow::Result<ExitCode> {
        if !matches!(self, LibtorchCommand::Serve(_)) {
            // Batch work whose every step peaks the same way; not `serve` (see the function).
            mcrl_trainer::keep_freed_tensor_memory();
        }
        match self {
            LibtorchCommand::Train(args) => train::run_train(args),
            LibtorchCommand::Embed(args) => train::run_embed(args),
            LibtorchCommand::Eval(args) => train::run_eval(args),
            LibtorchCommand::Dynamics(args) => dynamics::run(args),
            LibtorchCommand::Segment(args) => segment::run(args),
            LibtorchCommand::Serve(args) => serve::run(args),
        }
    }
}

/// The library's command line with the libtorch commands added.
fn cli() -> clap::Command {
    LibtorchCommand::augment_subcommands(mcrl::Cli::command())
}

fn main() -> ExitCode {
    let matches = cli().get_matches();
    let libtorch = matches
        .subcommand_name()
        .is_some_and(LibtorchCommand::has_subcommand);
    if !libtorch {
        return mcrl::Cli::run_matches(&matches);
    }
    let command = match LibtorchCommand::from_arg_matches(&matches) {
        Ok(command) => command,
        Err(e) => e.exit(),
    };
    let level = matches
        .get_one::<String>("log")
        .map_or("warn", String::as_str);
    commands::init_logging(level);
    commands::exit_code(command.run())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_torch_commands_table_lists_exactly_this_binarys_own_commands() {
        let cli = cli();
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
        let light = mcrl::Cli::command();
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
