//! [`RankEnv`]: which rank of which group this process is, read from torchrun's environment
//! (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT`), which Kubernetes
//! PyTorchJobs, Slurm scripts and `mcrl train --nproc-per-node` set the same way.

use crate::error::TrainError;

/// One rank's place in its group.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RankEnv {
    pub rank: usize,
    pub world_size: usize,
    pub local_rank: usize,
    pub master_addr: String,
    pub master_port: u16,
    /// torchrun's agent hosts the store (`TORCHELASTIC_USE_AGENT_STORE=True`): every rank is
    /// a client of it, rank 0 included.
    pub agent_store: bool,
    /// torchrun's restart count, so that a restarted group does not read the last one's keys.
    pub attempt: u32,
}

impl RankEnv {
    /// The rank described by the process environment; None when `WORLD_SIZE` is unset (a
    /// plain single-process run).
    pub fn from_env() -> Result<Option<Self>, TrainError> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// As [`RankEnv::from_env`], reading variables through `get` (tests).
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<Self>, TrainError> {
        let Some(world) = get("WORLD_SIZE") else {
            return Ok(None);
        };
        let bad = |reason: String| TrainError::Config(format!("torchrun environment: {reason}"));
        let number = |name: &str, value: &str| -> Result<usize, TrainError> {
            value
                .trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("{name}={value} is not a non-negative integer")))
        };
        let world_size = number("WORLD_SIZE", &world)?;
        if world_size == 0 {
            return Err(bad("WORLD_SIZE must be at least 1".into()));
        }
        let rank = match get("RANK") {
            Some(v) => number("RANK", &v)?,
            None => return Err(bad("WORLD_SIZE is set but RANK is not".into())),
        };
        if rank >= world_size {
            return Err(bad(format!(
                "RANK={rank} is not below WORLD_SIZE={world_size}"
            )));
        }
        let local_rank = match get("LOCAL_RANK") {
            Some(v) => number("LOCAL_RANK", &v)?,
            None => rank,
        };
        let master_addr = get("MASTER_ADDR").unwrap_or_else(|| "127.0.0.1".into());
        let master_port = match get("MASTER_PORT") {
            Some(v) => v
                .trim()
                .parse::<u16>()
                .map_err(|_| bad(format!("MASTER_PORT={v} is not a port number")))?,
            None if world_size == 1 => 29500,
            None => return Err(bad("WORLD_SIZE > 1 needs MASTER_PORT".into())),
        };
        let agent_store = get("TORCHELASTIC_USE_AGENT_STORE")
            .is_some_and(|v| v.eq_ignore_ascii_case("true") || v == "1");
        let attempt = get("TORCHELASTIC_RESTART_COUNT")
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0);
        Ok(Some(Self {
            rank,
            world_size,
            local_rank,
            master_addr,
            master_port,
            agent_store,
            attempt,
        }))
    }

    /// Whether this process starts the TCPStore server (rank 0, unless torchrun's agent has
    /// one running).
    pub fn hosts_store(&self) -> bool {
        self.rank == 0 && !self.agent_store
    }

    /// mcrl's keys in the store, apart from torchrun's own and from a previous attempt's.
    pub fn store_prefix(&self) -> String {
        format!("mcrl/attempt_{}", self.attempt)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Result<Option<RankEnv>, TrainError> {
        let map: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        RankEnv::from_lookup(|k| map.get(k).cloned())
    }

    #[test]
    fn torchruns_variables_are_read() {
        assert_eq!(env(&[]).expect("no env"), None);
        let e = env(&[
            ("WORLD_SIZE", "4"),
            ("RANK", "3"),
            ("LOCAL_RANK", "1"),
            ("MASTER_ADDR", "node0"),
            ("MASTER_PORT", "29400"),
            ("TORCHELASTIC_USE_AGENT_STORE", "True"),
            ("TORCHELASTIC_RESTART_COUNT", "2"),
        ])
        .expect("valid")
        .expect("a rank");
        assert_eq!((e.rank, e.world_size, e.local_rank), (3, 4, 1));
        assert_eq!((e.master_addr.as_str(), e.master_port), ("node0", 29400));
        assert!(e.agent_store && !e.hosts_store());
        assert_eq!(e.store_prefix(), "mcrl/attempt_2");
    }

    #[test]
    fn inconsistent_variables_are_refused_with_their_names() {
        let msg = |pairs: &[(&str, &str)]| env(pairs).expect_err("refused").to_string();
        assert!(msg(&[("WORLD_SIZE", "2")]).contains("RANK"));
        assert!(
            msg(&[("WORLD_SIZE", "2"), ("RANK", "2"), ("MASTER_PORT", "1")]).contains("RANK=2")
        );
        assert!(msg(&[("WORLD_SIZE", "x"), ("RANK", "0")]).contains("WORLD_SIZE=x"));
        assert!(msg(&[("WORLD_SIZE", "2"), ("RANK", "0")]).contains("MASTER_PORT"));
        let one = env(&[("WORLD_SIZE", "1"), ("RANK", "0")])
            .expect("valid")
            .expect("a rank");
        assert!(one.hosts_store());
    }
}
