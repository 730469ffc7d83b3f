//! How `mcrl` hands the libtorch subcommands ([`crate::commands::torch::TORCH_COMMANDS`]) to
//! `mcrl-train`: found next to this executable, exec'd with the same arguments, so exit codes,
//! signals and output are its own. Also lists those commands in `mcrl --help`.

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::ExitCode;

use crate::commands::torch::{about, TorchCommand, TORCH_COMMANDS};

/// The name of the second binary.
pub const TRAIN_BINARY: &str = "mcrl-train";

/// Whether this build has `mcrl-train` (the `torch` feature builds both binaries).
pub const BUILT_WITH_TORCH: bool = cfg!(feature = "torch");

const MISSING: &str = "this mcrl was built without libtorch, so it cannot train, embed or \
    evaluate; build it with `make build` (which installs libtorch) or \
    `cargo build --release --features torch` with LIBTORCH set";

/// The subcommand named on the command line: the first argument that is not the global
/// `--log LEVEL` option. None when a flag comes first (`--help`, `--version`). `help NAME` counts
/// as NAME, so that `mcrl help train` shows the full help too.
pub fn subcommand_of(args: &[OsString]) -> Option<(usize, &str)> {
    let mut i = 1;
    while let Some(arg) = args.get(i) {
        let arg = arg.to_str()?;
        if arg == "--log" {
            i += 2;
            continue;
        }
        if arg.starts_with("--log=") {
            i += 1;
            continue;
        }
        if arg.starts_with('-') {
            return None;
        }
        if arg == "help" {
            let next = args.get(i + 1)?.to_str()?;
            return Some((i + 1, next));
        }
        return Some((i, arg));
    }
    None
}

/// The command `mcrl` should hand to `mcrl-train`, if any.
pub fn routed(args: &[OsString]) -> Option<&'static TorchCommand> {
    let (_, name) = subcommand_of(args)?;
    TORCH_COMMANDS
        .iter()
        .find(|c| c.name == name && (!c.optional || BUILT_WITH_TORCH))
}

/// `mcrl-train` next to this executable (what `make build` and the images install), else on
/// PATH; `MCRL_TRAIN` overrides both.
pub fn train_binary() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("MCRL_TRAIN") {
        return Some(PathBuf::from(path));
    }
    let beside = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(|dir| dir.join(TRAIN_BINARY)))
        .filter(|p| p.is_file());
    beside.or_else(|| {
        std::env::var_os("PATH").and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|dir| dir.join(TRAIN_BINARY))
                .find(|p| p.is_file())
        })
    })
}

/// Replaces this process with `mcrl-train` and the same arguments (`help NAME` becomes
/// `NAME --help`). Returns only on failure.
pub fn exec(args: &[OsString], command: &TorchCommand) -> ExitCode {
    let Some(binary) = train_binary() else {
        if BUILT_WITH_TORCH {
            eprintln!(
                "error: `mcrl {}` runs in {TRAIN_BINARY}, which is not installed next to this mcrl \
                 nor on PATH; `make build` builds both (target/release/{TRAIN_BINARY})",
                command.name
            );
        } else {
            eprintln!("error: {MISSING}");
        }
        return ExitCode::FAILURE;
    };
    let mut rest: Vec<OsString> = args.iter().skip(1).cloned().collect();
    if let Some((i, _)) = subcommand_of(args) {
        if args[i - 1] == "help" {
            rest.remove(i - 2);
            rest.push("--help".into());
        }
    }
    let mut child = std::process::Command::new(&binary);
    child.args(&rest);
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let error = child.exec();
        eprintln!("error: cannot run {}: {error}", binary.display());
        if !BUILT_WITH_TORCH {
            eprintln!("error: {MISSING}");
        }
        ExitCode::FAILURE
    }
    #[cfg(not(unix))]
    match child.status() {
        Ok(status) => ExitCode::from(status.code().unwrap_or(1) as u8),
        Err(error) => {
            eprintln!("error: cannot run {}: {error}", binary.display());
            ExitCode::FAILURE
        }
    }
}

/// `mcrl`'s clap command with the `mcrl-train` commands listed (their arguments are passed
/// through unparsed; `mcrl NAME --help` shows the real ones).
pub fn with_torch_commands(mut cli: clap::Command) -> clap::Command {
    for command in TORCH_COMMANDS {
        if cli.find_subcommand(command.name).is_some() {
            continue;
        }
        let about = if BUILT_WITH_TORCH {
            about(command.name).to_string()
        } else {
            format!(
                "{} (needs a build with libtorch: make build)",
                about(command.name)
            )
        };
        cli = cli.subcommand(
            clap::Command::new(command.name)
                .about(about)
                .disable_help_flag(true)
                .arg(
                    clap::Arg::new("args")
                        .num_args(0..)
                        .trailing_var_arg(true)
                        .allow_hyphen_values(true),
                ),
        );
    }
    cli
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(line: &str) -> Vec<OsString> {
        line.split_whitespace().map(OsString::from).collect()
    }

    #[test]
    fn finds_the_subcommand_after_global_options() {
        assert_eq!(
            subcommand_of(&args("mcrl train --store s")),
            Some((1, "train"))
        );
        assert_eq!(
            subcommand_of(&args("mcrl --log debug embed")),
            Some((3, "embed"))
        );
        assert_eq!(
            subcommand_of(&args("mcrl --log=info eval")),
            Some((2, "eval"))
        );
        assert_eq!(subcommand_of(&args("mcrl help train")), Some((2, "train")));
        assert_eq!(subcommand_of(&args("mcrl --version")), None);
        assert_eq!(subcommand_of(&args("mcrl")), None);
    }

    #[test]
    fn training_commands_are_routed_and_the_rest_are_not() {
        assert_eq!(
            routed(&args("mcrl train --store s")).map(|c| c.name),
            Some("train")
        );
        assert!(routed(&args("mcrl ingest logs --store s")).is_none());
        assert!(routed(&args("mcrl sql q --store s")).is_none());
        assert_eq!(
            routed(&args("mcrl serve --store s")).is_some(),
            BUILT_WITH_TORCH
        );
    }
}
