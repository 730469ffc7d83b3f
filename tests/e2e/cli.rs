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
        "ingest", "sql", "cluster", "synth", "serve", "bench", "verify", "train", "embed", "eval",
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

#[test]
fn bench_ingest_reports_medians_of_its_rounds_as_ratios_over_the_floor() {
    let log = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/e2e/golden/golden_10s.mcap"
    );
    let out = run_mcrl(&[
        "bench", "ingest", log, "--jobs", "2", "--rounds", "2", "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("JSON on stdout");
    assert_eq!(report["rounds"], 2);
    assert!(report["messages"].as_u64().unwrap_or(0) > 0, "{report}");
    let floor_s = report["floor"]["seconds"]
        .as_f64()
        .expect("the floor's time");
    let floors = report["floors"].as_array().expect("the floors");
    assert_eq!(floors.len(), 3, "{report}");
    assert!(floors
        .iter()
        .all(|f| f["seconds"].as_f64().unwrap_or(0.0) > 0.0));
    let runs = report["ingest"].as_array().expect("the ingest runs");
    assert_eq!(
        runs.iter().map(|r| r["jobs"].as_u64()).collect::<Vec<_>>(),
        [Some(1), Some(2)]
    );
    for run in runs {
        let seconds = run["seconds"].as_f64().expect("a time");
        let ratio = run["ratio_over_floor"].as_f64().expect("a ratio");
        assert!((ratio - floor_s / seconds).abs() < 1e-9, "{run}");
        assert_eq!(run["triplets"], runs[0]["triplets"]);
    }
    let ceiling = &report["one_core_ceiling"];
    let expected = floor_s
        / (ceiling["read_seconds"].as_f64().unwrap_or(f64::NAN)
            + ceiling["observation_seconds"].as_f64().unwrap_or(f64::NAN));
    assert!((ceiling["ratio_over_floor"].as_f64().unwrap_or(f64::NAN) - expected).abs() < 1e-9);
    // Zero rounds is a usage error, not an empty report.
    let out = run_mcrl(&["bench", "ingest", log, "--rounds", "0"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--rounds"), "{}", stderr(&out));
}
