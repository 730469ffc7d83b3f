//! `--nproc-per-node N`: starts N ranks of the same command on this machine with torchrun's
//! environment, prefixes each rank's output lines with `[rank R]`, and supervises them as
//! torchrun does: when one rank fails, the others get `grace` to notice and exit by
//! themselves (their error names the lost rank), then are terminated. Each rank leads a
//! process group of its own; SIGINT and SIGTERM sent to the supervisor are passed on to every
//! rank's group, and ranks die with the supervisor (`PR_SET_PDEATHSIG`), so none is left behind.

use std::ffi::OsString;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicI32, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::error::TrainError;

/// What to start and how.
#[derive(Clone, Debug)]
pub struct LaunchSpec {
    pub program: std::path::PathBuf,
    /// The rank's arguments (without `--nproc-per-node`).
    pub args: Vec<OsString>,
    pub nproc: usize,
    /// Rank 0's standard output is passed through unprefixed (it holds `--json`'s report).
    pub raw_rank0_stdout: bool,
    /// How long the other ranks get to exit by themselves once one has failed.
    pub grace: Duration,
}

/// How the ranks ended.
#[derive(Clone, Debug)]
pub struct LaunchOutcome {
    pub statuses: Vec<ExitStatus>,
}

impl LaunchOutcome {
    pub fn success(&self) -> bool {
        self.statuses.iter().all(ExitStatus::success)
    }
}

/// A SIGINT or SIGTERM the supervisor received and has not yet passed on (0: none).
static PENDING_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn remember_signal(signal: libc::c_int) {
    PENDING_SIGNAL.store(signal, Ordering::SeqCst);
}

/// From now on SIGINT and SIGTERM are remembered for [`supervise`] to pass on, instead of
/// ending the supervisor (and, through PR_SET_PDEATHSIG, killing the ranks outright).
fn catch_stop_signals() {
    let handler: extern "C" fn(libc::c_int) = remember_signal;
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores into an atomic, which is async-signal-safe.
        unsafe { libc::signal(signal, handler as libc::sighandler_t) };
    }
}

fn signal_groups(children: &[Child], statuses: &[Option<ExitStatus>], signal: libc::c_int) {
    for (child, status) in children.iter().zip(statuses) {
        if status.is_none() {
            // SAFETY: signalling the process group that our own child leads.
            unsafe { libc::kill(-(child.id() as libc::pid_t), signal) };
        }
    }
}

/// A free TCP port on the loopback interface for the rendezvous.
fn free_port() -> Result<u16, TrainError> {
    let listener = TcpListener::bind("127.0.0.1:0").map_err(TrainError::io(
        "bind a rendezvous port on",
        Path::new("127.0.0.1"),
    ))?;
    listener
        .local_addr()
        .map(|a| a.port())
        .map_err(TrainError::io(
            "read the rendezvous port of",
            Path::new("127.0.0.1"),
        ))
}

fn describe(status: &ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with status {c}"),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => "ended".into(),
    }
}

fn forward(
    source: impl Read + Send + 'static,
    prefix: Option<String>,
    to_stderr: bool,
) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let reader = BufReader::new(source);
        for line in reader.split(b'\n') {
            let Ok(line) = line else { break };
            let mut out: Box<dyn Write> = if to_stderr {
                Box::new(std::io::stderr().lock())
            } else {
                Box::new(std::io::stdout().lock())
            };
            if let Some(p) = &prefix {
                let _ = out.write_all(p.as_bytes());
            }
            let _ = out.write_all(&line);
            let _ = out.write_all(b"\n");
        }
    })
}

fn spawn_rank(spec: &LaunchSpec, rank: usize, port: u16) -> Result<Child, TrainError> {
    let mut cmd = Command::new(&spec.program);
    cmd.args(&spec.args)
        .env("RANK", rank.to_string())
        .env("LOCAL_RANK", rank.to_string())
        .env("GROUP_RANK", "0")
        .env("WORLD_SIZE", spec.nproc.to_string())
        .env("LOCAL_WORLD_SIZE", spec.nproc.to_string())
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", port.to_string())
        .env_remove("TORCHELASTIC_USE_AGENT_STORE")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // SAFETY: prctl and setpgid are async-signal-safe. The child dies with the supervisor,
    // and leads a process group of its own, so that stopping it reaches whatever it started.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL, 0, 0, 0);
            libc::setpgid(0, 0);
            Ok(())
        });
    }
    cmd.spawn()
        .map_err(TrainError::io("start a rank with", &spec.program))
}

/// Starts the ranks and waits for them; see the module doc.
pub fn launch(spec: &LaunchSpec) -> Result<LaunchOutcome, TrainError> {
    if spec.nproc == 0 {
        return Err(TrainError::Config(
            "--nproc-per-node must be at least 1".into(),
        ));
    }
    let port = free_port()?;
    catch_stop_signals();
    let mut children = Vec::with_capacity(spec.nproc);
    let mut pipes = Vec::new();
    for rank in 0..spec.nproc {
        let mut child = match spawn_rank(spec, rank, port) {
            Ok(c) => c,
            Err(e) => {
                for c in &mut children {
                    let _ = Child::kill(c);
                }
                return Err(e);
            }
        };
        let prefix = format!("[rank {rank}] ");
        if let Some(out) = child.stdout.take() {
            let raw = rank == 0 && spec.raw_rank0_stdout;
            pipes.push(forward(out, (!raw).then(|| prefix.clone()), false));
        }
        if let Some(err) = child.stderr.take() {
            pipes.push(forward(err, Some(prefix), true));
        }
        children.push(child);
    }
    let statuses = supervise(&mut children, spec.grace);
    for p in pipes {
        let _ = p.join();
    }
    Ok(LaunchOutcome { statuses })
}

fn supervise(children: &mut [Child], grace: Duration) -> Vec<ExitStatus> {
    let mut statuses: Vec<Option<ExitStatus>> = vec![None; children.len()];
    let mut failed_at: Option<Instant> = None;
    let mut terminated_at: Option<Instant> = None;
    loop {
        for (rank, child) in children.iter_mut().enumerate() {
            if statuses[rank].is_some() {
                continue;
            }
            if let Ok(Some(status)) = child.try_wait() {
                if !status.success() && failed_at.is_none() {
                    eprintln!(
                        "mcrl: rank {rank} (pid {}) {}; the other ranks stop too",
                        child.id(),
                        describe(&status)
                    );
                    failed_at = Some(Instant::now());
                }
                statuses[rank] = Some(status);
            }
        }
        if statuses.iter().all(Option::is_some) {
            break;
        }
        let pending = PENDING_SIGNAL.swap(0, Ordering::SeqCst);
        if pending != 0 {
            signal_groups(children, &statuses, pending);
        }
        let now = Instant::now();
        if let Some(t) = failed_at {
            if terminated_at.is_none() && now.duration_since(t) >= grace {
                signal_groups(children, &statuses, libc::SIGTERM);
                terminated_at = Some(now);
            }
        }
        if terminated_at.is_some_and(|t| now.duration_since(t) >= Duration::from_secs(5)) {
            signal_groups(children, &statuses, libc::SIGKILL);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    statuses.into_iter().flatten().collect()
}

/// `args` without `--nproc-per-node N` / `--nproc-per-node=N`.
pub fn strip_nproc(args: &[OsString]) -> Vec<OsString> {
    let mut out = Vec::with_capacity(args.len());
    let mut skip = false;
    for a in args {
        if skip {
            skip = false;
            continue;
        }
        match a.to_str() {
            Some("--nproc-per-node") => skip = true,
            Some(s) if s.starts_with("--nproc-per-node=") => {}
            _ => out.push(a.clone()),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_launch_flag_is_removed_in_both_spellings() {
        let args: Vec<OsString> = [
            "train",
            "--nproc-per-node",
            "2",
            "--store",
            "s",
            "--nproc-per-node=3",
        ]
        .iter()
        .map(OsString::from)
        .collect();
        let kept: Vec<String> = strip_nproc(&args)
            .into_iter()
            .map(|s| s.to_string_lossy().into_owned())
            .collect();
        assert_eq!(kept, ["train", "--store", "s"]);
    }

    #[test]
    fn a_failing_rank_stops_the_others_and_fails_the_launch() {
        // Rank 1 fails at once; rank 0 would sleep for a minute but is terminated after the
        // grace period.
        let spec = LaunchSpec {
            program: "/bin/sh".into(),
            args: vec![
                "-c".into(),
                "if [ \"$RANK\" = 1 ]; then echo bye >&2; exit 3; fi; sleep 60".into(),
            ],
            nproc: 2,
            raw_rank0_stdout: false,
            grace: Duration::from_millis(200),
        };
        let t0 = Instant::now();
        let out = launch(&spec).expect("launched");
        assert!(!out.success());
        assert_eq!(out.statuses[1].code(), Some(3));
        assert_eq!(out.statuses[0].signal(), Some(libc::SIGTERM));
        assert!(t0.elapsed() < Duration::from_secs(30));
    }

    #[test]
    fn ranks_see_torchruns_environment() {
        let spec = LaunchSpec {
            program: "/bin/sh".into(),
            args: vec![
                "-c".into(),
                "test \"$WORLD_SIZE\" = 3 && test \"$LOCAL_RANK\" = \"$RANK\" && test -n \"$MASTER_PORT\"".into(),
            ],
            nproc: 3,
            raw_rank0_stdout: true,
            grace: Duration::from_secs(1),
        };
        assert!(launch(&spec).expect("launched").success());
    }
}
