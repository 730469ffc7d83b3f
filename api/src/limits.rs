//! What bounds the server's work: admission gates for the expensive kinds of request (SQL,
//! searches with a large `k`, image and window downloads) that answer 429 with `Retry-After`
//! instead of queueing, the SQL runtime (DataFusion on its own threads, at a lower CPU priority,
//! so that `/healthz` and searches keep answering while SQL is saturated), and the memory bound
//! those limits add up to.

use std::future::Future;
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::ApiError;
use crate::ServeConfig;

/// Searches with a `k` above this take a permit of the large-search gate.
pub const LARGE_K: usize = 100;

/// Seconds a client is told to wait after a 429.
pub const RETRY_AFTER_S: u64 = 1;

/// A counting gate: a request of its kind either gets a permit at once or a 429.
pub struct Gate {
    sem: Arc<Semaphore>,
    size: usize,
    what: &'static str,
    flag: &'static str,
}

impl Gate {
    pub fn new(size: usize, what: &'static str, flag: &'static str) -> Self {
        let size = size.max(1);
        Self {
            sem: Arc::new(Semaphore::new(size)),
            size,
            what,
            flag,
        }
    }

    /// A permit, or a 429 saying how many may run at once.
    pub fn enter(&self) -> Result<OwnedSemaphorePermit, ApiError> {
        self.sem
            .clone()
            .try_acquire_owned()
            .map_err(|_| ApiError::Busy {
                message: format!(
                    "{} {} are already running (the most at once, {}); retry in {RETRY_AFTER_S} s",
                    self.size, self.what, self.flag
                ),
                retry_after_s: RETRY_AFTER_S,
            })
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// Permits in use now.
    pub fn in_use(&self) -> usize {
        self.size - self.sem.available_permits()
    }
}

/// The gates of one server.
pub struct Limits {
    pub sql: Gate,
    pub large_search: Gate,
    pub download: Gate,
    /// Trajectory predictions (each runs a network on a blocking thread).
    pub predict: Gate,
}

impl Limits {
    pub fn new(cfg: &ServeConfig) -> Self {
        Self {
            sql: Gate::new(cfg.sql_concurrency, "SQL queries", "--sql-concurrency"),
            large_search: Gate::new(
                cfg.large_search_concurrency,
                "searches with k > 100",
                "--search-concurrency",
            ),
            download: Gate::new(
                cfg.download_concurrency,
                "image or window downloads",
                "--download-concurrency",
            ),
            predict: Gate::new(
                cfg.large_search_concurrency,
                "trajectory predictions",
                "--search-concurrency",
            ),
        }
    }
}

/// A tokio runtime for DataFusion alone, shut down in the background when dropped (dropping a
/// runtime from inside another one's async context would otherwise panic).
pub struct SqlRuntime {
    rt: Option<tokio::runtime::Runtime>,
}

/// `nice` value of the SQL threads: they get the CPU when the HTTP threads leave it.
#[cfg(target_os = "linux")]
const SQL_NICE: libc::c_int = 10;

fn lower_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: gettid and setpriority take no pointers; on Linux the nice value is per thread,
    // so this lowers only the calling (SQL) thread.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, SQL_NICE);
    }
}

impl SqlRuntime {
    pub fn new(threads: usize) -> Result<Self, ApiError> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads.max(1))
            .max_blocking_threads(threads.max(1) * 4)
            .thread_name("mcrl-sql")
            .on_thread_start(lower_priority)
            .enable_all()
            .build()
            .map_err(|e| ApiError::Internal(format!("cannot start the SQL runtime: {e}")))?;
        Ok(Self { rt: Some(rt) })
    }

    pub fn spawn<F>(&self, f: F) -> Result<tokio::task::JoinHandle<F::Output>, ApiError>
    where
        F: Future + Send + 'static,
        F::Output: Send + 'static,
    {
        self.rt
            .as_ref()
            .map(|rt| rt.spawn(f))
            .ok_or_else(|| ApiError::Unavailable("the SQL runtime is shut down".into()))
    }
}

impl Drop for SqlRuntime {
    fn drop(&mut self) {
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// Working memory outside DataFusion's pool that one query may hold at once, estimated: the
/// batches in flight (partitions × a pipeline of a few batches × the widest batch, whose
/// computed columns are capped at `batch_rows × value cap` each) and the encoded result.
pub fn sql_untracked_bytes(cfg: &ServeConfig) -> usize {
    let batch = cfg.sql_batch_rows * cfg.sql_value_bytes;
    cfg.sql_threads.max(1) * 4 * batch + cfg.sql_max_bytes
}

/// The memory the server's limits add up to, besides the loaded index (see the README):
/// SQL (pools + untracked), request bodies, downloads and large searches.
pub fn request_memory_bound(cfg: &ServeConfig) -> usize {
    let sql = cfg.sql_concurrency * (cfg.sql_memory_bytes + sql_untracked_bytes(cfg));
    // A body, and what it parses into (windows and embeddings are refused while parsed once
    // they are longer than any valid one, so a body parses into at most a few times itself).
    let bodies = cfg.concurrency * cfg.max_body_bytes * 5;
    // A download decodes one page of a Parquet column (images: a few MB).
    let downloads = cfg.download_concurrency * (16 << 20);
    // k ≤ 1000 results of ≈1 KiB JSON each, and the per-thread heaps.
    let searches = cfg.concurrency * (2 << 20);
    sql + bodies + downloads + searches
}

/// Resident memory of this process now (Linux: `/proc/self/statm`).
pub fn rss_bytes() -> Option<usize> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: usize = statm.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf takes no pointers.
    #[cfg(target_os = "linux")]
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(4096) as usize;
    #[cfg(not(target_os = "linux"))]
    let page = 4096;
    Some(pages * page)
}

/// Bytes a loaded catalog holds, estimated: the packed matrices, per-row ids, maps and
/// filters, HNSW graphs, and the triplet metadata.
pub fn index_bytes(c: &crate::catalog::Catalog) -> usize {
    let triplets = c.triplets.metas.len() * 320;
    let models: usize = c
        .models
        .values()
        .map(|m| {
            let rows = m.ids.len();
            let mut b = m.locomotion.exact.size_bytes() + m.scene.exact.size_bytes() + rows * 200;
            if m.scene.hnsw.is_some() || m.locomotion.hnsw.is_some() {
                b += 2 * rows * (m.dim * 4 + 512);
            }
            b
        })
        .sum();
    triplets + models
}
