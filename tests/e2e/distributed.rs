//! Data-parallel training through the real binaries (SPEC §10): `mcrl train --nproc-per-node 2`
//! against one process with twice the batch (every step's loss and every weight), `mcrl embed
//! --nproc-per-node 2`, a rank killed with SIGKILL and one stopped with SIGSTOP (the others
//! stop, name it, and leave no process behind), `--resume` at another world size, an injected
//! parameter mismatch, and a launch by PyTorch's own `torchrun --no-python`.
//!
//! The stores are the trainer's synthetic triplets; the model is the nano preset on CPU, one
//! libtorch thread per rank.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::common::{scratch, stderr, stdout};

fn mcrl_train() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mcrl-train"))
}

/// A synthetic store of 2 train logs × 40 triplets and one test log.
fn store(name: &str) -> PathBuf {
    let root = scratch(name);
    mcrl_trainer::synthetic::make_store(&root, 2, 1, 40).expect("synthetic store");
    root
}

/// `train` arguments of a tiny, deterministic run.
fn train_args(store: &Path, model: &str, batch: usize, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "train",
        "--store",
        &store.display().to_string(),
        "--model-id",
        model,
        "--device",
        "cpu",
        "--vision",
        "swin-nano",
        "--batch-size",
        &batch.to_string(),
        "--lr-start",
        "1e-3",
        "--lr-peak",
        "1e-3",
        "--warmup-epochs",
        "0",
        "--seed",
        "7",
        "--torch-threads",
        "1",
        "--loader-threads",
        "1",
        "--no-embed",
        "--quiet",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn run(args: &[String]) -> Output {
    mcrl_train().args(args).output().expect("mcrl-train runs")
}

fn json_of(o: &Output) -> serde_json::Value {
    let text = stdout(o);
    let start = text
        .find('{')
        .unwrap_or_else(|| panic!("no JSON in: {text}"));
    serde_json::from_str(&text[start..]).unwrap_or_else(|e| panic!("bad JSON ({e}): {text}"))
}

/// The F32 tensors of a safetensors file, read by hand (8-byte header length, JSON header).
fn safetensors(path: &Path) -> HashMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).expect("read safetensors");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header");
    let data = &bytes[8 + n..];
    let mut out = HashMap::new();
    for (name, info) in header.as_object().expect("object") {
        if name == "__metadata__" || info["dtype"] != "F32" {
            continue;
        }
        let off = &info["data_offsets"];
        let (a, b) = (off[0].as_u64().unwrap_or(0), off[1].as_u64().unwrap_or(0));
        let values = data[a as usize..b as usize]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name.clone(), values);
    }
    out
}

fn checkpoint_weights(store: &Path, model: &str) -> HashMap<String, Vec<f32>> {
    safetensors(
        &store
            .join("models")
            .join(model)
            .join("ckpt/weights.safetensors"),
    )
}

fn step_losses(store: &Path, model: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(store.join("models").join(model).join("metrics.json"))
        .expect("metrics.json");
    let metrics: serde_json::Value = serde_json::from_str(&text).expect("metrics JSON");
    metrics
        .as_array()
        .expect("array")
        .iter()
        .flat_map(|m| m["losses"].as_array().cloned().unwrap_or_default())
        .filter_map(|v| v.as_f64())
        .collect()
}

#[test]
fn two_ranks_train_the_model_of_one_process_with_twice_the_batch() {
    let root = store("dist-equal");
    let one = run(&train_args(&root, "one", 16, &["--max-steps", "4"]));
    assert!(one.status.success(), "{}", stderr(&one));
    let two = run(&train_args(
        &root,
        "two",
        8,
        &["--max-steps", "4", "--nproc-per-node", "2", "--json"],
    ));
    assert!(two.status.success(), "{}", stderr(&two));
    let report = json_of(&two);
    assert_eq!(report["world_size"], 2);
    assert_eq!(report["global_batch"], 16);
    assert_eq!(report["negatives"], "global");
    // 80 training triplets: 5 global batches of 16 fit, and the run stops at step 4.
    assert_eq!(report["global_step"], 4);
    assert!(report["samples_per_s"].as_f64().unwrap_or(0.0) > 0.0);

    let (a, b) = (step_losses(&root, "one"), step_losses(&root, "two"));
    assert_eq!(a.len(), 4, "{a:?}");
    assert_eq!(a.len(), b.len());
    for (step, (x, y)) in a.iter().zip(&b).enumerate() {
        let rel = (x - y).abs() / x.abs().max(1e-12);
        assert!(rel <= 1e-5, "step {step}: loss {x} vs {y} ({rel:.2e})");
    }
    let (wa, wb) = (
        checkpoint_weights(&root, "one"),
        checkpoint_weights(&root, "two"),
    );
    assert_eq!(wa.len(), wb.len());
    // numpy.allclose(rtol=1e-5, atol=2e-5). The floor is 2 % of one Adam step at lr 1e-3:
    // with Adam's ε = 1e-8, a gradient component near 1e-10, where one backward over 16 and
    // two over 8 (summed) differ in float32, moves its weight by anything up to ±lr/100
    // (seen: 2.6e-6 after 4 steps). trainer/tests/distributed.rs raises ε to hold the same
    // comparison to atol 1e-6. A wrong share or a missing rank shows in the losses above and
    // moves weights by ~lr.
    let mut worst = 0f64;
    for (name, x) in &wa {
        let y = &wb[name];
        for (i, (p, q)) in x.iter().zip(y).enumerate() {
            let (p, q) = (f64::from(*p), f64::from(*q));
            worst = worst.max((p - q).abs());
            assert!(
                (p - q).abs() <= 2e-5 + 1e-5 * q.abs(),
                "{name}[{i}]: {p} vs {q}"
            );
        }
    }
    println!("largest weight difference after 4 steps: {worst:.3e}");

    // Embedding splits the logs over two processes; together they embed every log once.
    let embed = mcrl_train()
        .args([
            "embed",
            "--store",
            &root.display().to_string(),
            "--model-id",
            "two",
            "--device",
            "cpu",
            "--nproc-per-node",
            "2",
        ])
        .output()
        .expect("embed runs");
    assert!(embed.status.success(), "{}", stderr(&embed));
    let embedded = root.join("embeddings/model=two");
    let mut logs: Vec<String> = std::fs::read_dir(&embedded)
        .expect("embeddings folder")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("log="))
        .collect();
    logs.sort();
    assert_eq!(
        logs,
        ["log=20210910_00", "log=20210910_01", "log=20211010_00"]
    );
}

/// The pids of `parent`'s children whose environment says RANK=`rank`.
fn rank_pid(parent: u32, rank: usize) -> Option<u32> {
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        let ppid = stat
            .rsplit(')')
            .next()
            .and_then(|rest| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let env = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
        let wanted = format!("RANK={rank}");
        if env.split(|&b| b == 0).any(|kv| kv == wanted.as_bytes()) {
            return Some(pid);
        }
    }
    None
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        !s.rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z')
    })
}

/// Starts a long two-rank run, waits for its first checkpoint, sends `signal` to rank 1 and
/// returns the launcher's output, how long it took to end after the signal, and rank 1's pid.
fn signal_rank_one(
    root: &Path,
    model: &str,
    signal: i32,
    timeout_s: &str,
) -> (Output, Duration, u32) {
    let args = train_args(
        root,
        model,
        8,
        &[
            "--epochs",
            "400",
            "--nproc-per-node",
            "2",
            "--dist-timeout-s",
            timeout_s,
        ],
    );
    let child = mcrl_train()
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("launch");
    let ckpt = root.join("models").join(model).join("ckpt/state.json");
    let t0 = Instant::now();
    while !ckpt.is_file() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint after 120 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let victim = rank_pid(child.id(), 1).expect("rank 1's process");
    // SAFETY: signalling a child process of the test.
    unsafe { libc::kill(victim as libc::pid_t, signal) };
    let sent = Instant::now();
    let out = child.wait_with_output().expect("launcher ends");
    (out, sent.elapsed(), victim)
}

#[test]
fn a_killed_rank_ends_the_run_and_resume_continues_at_another_world_size() {
    let root = store("dist-kill");
    let (out, took, victim) = signal_rank_one(&root, "m", libc::SIGKILL, "20");
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("rank 1 (pid"), "{err}");
    assert!(err.contains("killed by signal 9"), "{err}");
    // Rank 0 noticed by itself, and named the lost rank.
    assert!(
        err.contains("[rank 0]") && err.contains("rank 1 is lost"),
        "{err}"
    );
    assert!(took < Duration::from_secs(20 + 15), "{took:?}");
    assert!(!alive(victim));
    // The last good checkpoint is whole: resume it alone, for one more epoch.
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("models/m/ckpt/state.json")).expect("state"),
    )
    .expect("state JSON");
    let done = state["epochs_done"].as_u64().expect("epochs_done");
    assert!(done >= 1);
    let resumed = run(&train_args(
        &root,
        "m",
        8,
        &["--resume", "--epochs", &(done + 1).to_string(), "--json"],
    ));
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    let report = json_of(&resumed);
    assert_eq!(report["start_epoch"].as_u64(), Some(done));
    assert_eq!(report["epochs_done"].as_u64(), Some(done + 1));
    assert_eq!(report["world_size"], 1);
}

#[test]
fn a_rank_that_stops_answering_is_named_within_the_timeout() {
    let root = store("dist-stop");
    let (out, took, victim) = signal_rank_one(&root, "m", libc::SIGSTOP, "4");
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("rank 1 is lost"), "{err}");
    // 4 s of timeout, the heartbeat check, then the supervisor's grace and kill.
    assert!(took < Duration::from_secs(4 + 30), "{took:?}");
    assert!(!alive(victim), "the stopped rank was left behind");
}

#[test]
fn an_injected_parameter_mismatch_stops_the_run() {
    let root = store("dist-mismatch");
    let out = mcrl_train()
        .args(train_args(
            &root,
            "m",
            8,
            &["--epochs", "1", "--nproc-per-node", "2"],
        ))
        .env("MCRL_TEST_PERTURB_RANK", "1")
        .output()
        .expect("runs");
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("rank 1's parameters differ from rank 0's"),
        "{err}"
    );
    // Nothing was published for the epoch whose parameters disagreed.
    assert!(!root.join("models/m/ckpt/state.json").exists());
    // --sync-bn is refused where there is no BatchNorm to synchronise.
    let refused = run(&train_args(&root, "bn", 8, &["--epochs", "1", "--sync-bn"]));
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("no BatchNorm"),
        "{}",
        stderr(&refused)
    );
}

#[test]
fn torchrun_launches_mcrl_train_ranks() {
    let Some(torch_path) = std::env::var_os("MCRL_TORCH_PYTHONPATH") else {
        panic!(
            "MCRL_TORCH_PYTHONPATH is unset: run `make test`, which installs PyTorch for this test"
        );
    };
    let root = store("dist-torchrun");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port");
    let mut args: Vec<String> = [
        "-m",
        "torch.distributed.run",
        "--no-python",
        "--nnodes",
        "1",
        "--nproc-per-node",
        "2",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        &port.to_string(),
        env!("CARGO_BIN_EXE_mcrl-train"),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(train_args(&root, "m", 8, &["--max-steps", "3", "--json"]));
    let out = Command::new(crate::common::python())
        .args(&args)
        .env("PYTHONPATH", torch_path)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .expect("torchrun runs");
    assert!(out.status.success(), "{}\n{}", stdout(&out), stderr(&out));
    let report = json_of(&out);
    assert_eq!(report["world_size"], 2);
    assert_eq!(report["global_step"], 3);
    assert!(root.join("models/m/ckpt/weights.safetensors").is_file());
}
