//! The command line as a user meets it: one `mcrl` that lists and explains every command,
//! starts without libtorch, and hands the libtorch commands to `mcrl-train` transparently.

use crate::common::*;

/// Whether an executable records a dependency on libtorch (its DT_NEEDED names are plain
/// strings in the file).
fn links_libtorch(path: &str) -> bool {
    let bytes = std::fs::read(path).expect("the binary is readable");
    bytes
        .windows(b"libtorch_cpu.so".len())
        .any(|w| w == b"libtorch_cpu.so")
}

#[test]
fn help_lists_every_command_including_the_libtorch_ones() {
    let out = run_mcrl(&["--help"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let help = stdout(&out);
    for command in [
        "ingest", "sql", "cluster", "synth", "serve", "bench", "train", "embed", "eval",
    ] {
        assert!(
            help.lines()
                .any(|l| l.trim_start().starts_with(&format!("{command} "))),
            "mcrl --help does not list {command}:\n{help}"
        );
    }
    assert!(
        help.contains("Pretrain the three MCRL4OR encoders"),
        "{help}"
    );
}

#[test]
fn mcrl_does_not_link_libtorch() {
    assert!(!links_libtorch(env!("CARGO_BIN_EXE_mcrl")));
    let out = run_mcrl(&["--version"]);
    assert!(out.status.success());
    assert!(stdout(&out).starts_with("mcrl "), "{}", stdout(&out));
}

#[cfg(feature = "torch")]
#[test]
fn libtorch_commands_run_in_mcrl_train_with_their_full_help() {
    assert!(links_libtorch(env!("CARGO_BIN_EXE_mcrl-train")));
    for args in [
        &["train", "--help"][..],
        &["help", "train"],
        &["--log", "info", "train", "--help"],
    ] {
        let out = run_mcrl(args);
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
        let help = stdout(&out);
        assert!(
            help.contains("--model-id") && help.contains("--vision"),
            "{args:?}: {help}"
        );
    }
    // Errors come from mcrl-train as if from mcrl.
    let out = run_mcrl(&["embed", "--store", "/nonexistent/store", "--model-id", "m"]);
    assert!(!out.status.success());
    assert!(stderr(&out).starts_with("error:"), "{}", stderr(&out));
    // serve, too, runs in mcrl-train (for the query encoders).
    let out = run_mcrl(&["serve", "--help"]);
    assert!(out.status.success() && stdout(&out).contains("--index"));
}

#[cfg(not(feature = "torch"))]
#[test]
fn without_libtorch_the_training_commands_say_how_to_get_it() {
    let out = crate::common::mcrl()
        .args(["train", "--store", "s", "--model-id", "m"])
        .env("MCRL_TRAIN", "/nonexistent/mcrl-train")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(stderr(&out).contains("make build"), "{}", stderr(&out));
}
