//! `mcrl serve`: retrieval and SQL over HTTP, with a page to look at the results.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, ValueEnum};
use mcrl_api::{IndexKind, ServeConfig};

#[derive(Clone, Copy, ValueEnum)]
enum IndexArg {
    Exact,
    Hnsw,
}

/// Serve kNN cross-modal retrieval and read-only SQL over the store.
///
/// Endpoints (JSON, under /v1; OpenAPI at /v1/openapi.json): POST /v1/search/scenes
/// (locomotion → scene), POST /v1/search/locomotion (scene → locomotion), GET /v1/triplets/{id},
/// GET /v1/triplets/{id}/image, GET /v1/models, POST /v1/sql, GET /healthz, GET /metrics.
/// The page at / plots a locomotion window and shows the retrieved scenes.
///
///   mcrl serve --store store/
///
///   curl -s localhost:8080/v1/search/scenes -d '{"triplet_id": "20210910_13:0", "k": 5}' -H 'content-type: application/json'
///
/// New embeddings that land in the store are picked up without a restart.
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct ServeArgs {
    /// Store root: a local folder, a file:// URL or s3://bucket/prefix (pulled into --work-dir).
    #[arg(long)]
    store: String,
    /// Local copy of an s3:// store (default: a cache folder named after the URL).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Seconds between pulls of an s3:// store (0: pull once at start).
    #[arg(long, default_value_t = 60)]
    pull_s: u64,
    /// Address to listen on (loopback by default; use 0.0.0.0:8080 inside a container).
    #[arg(long, default_value = ServeConfig::DEFAULT_ADDR)]
    addr: SocketAddr,
    /// Model used when a request names none (default: the newest).
    #[arg(long)]
    model: Option<String>,
    /// Bearer token required on every endpoint but /healthz.
    #[arg(long, env = "MCRL_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Search index: exact (default) or HNSW (approximate, for large stores).
    #[arg(long, value_enum, default_value = "exact")]
    index: IndexArg,
    /// Largest request body in bytes (a search by image carries a base64 JPEG).
    #[arg(long, default_value_t = ServeConfig::DEFAULT_MAX_BODY_BYTES)]
    max_body_bytes: usize,
    /// Requests served at once (more wait, up to --timeout-s); /healthz never waits.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_CONCURRENCY)]
    concurrency: usize,
    /// Seconds a request may take.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_TIMEOUT_S)]
    timeout_s: u64,
    /// Most rows a SQL query may return.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_ROW_LIMIT)]
    sql_row_limit: usize,
    /// Seconds a SQL query may take: parse, plan, execution and encoding together.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_TIMEOUT_S)]
    sql_timeout_s: u64,
    /// SQL queries run at once; more are answered 429 with Retry-After.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_CONCURRENCY)]
    sql_concurrency: usize,
    /// Threads that run SQL (at a lower CPU priority than the HTTP threads); default: all cores.
    #[arg(long)]
    sql_threads: Option<usize>,
    /// Working memory of one SQL query in MiB (DataFusion memory pool); sorts, aggregations
    /// and repartitions spill past it, joins and the rest fail with a 422.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_MEMORY_MB)]
    sql_memory_mb: usize,
    /// Spill files one SQL query may write, in MiB (0: no spilling).
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_SPILL_MB)]
    sql_spill_mb: u64,
    /// Folder for SQL spill files (default: the system's temporary folder).
    #[arg(long)]
    sql_spill_dir: Option<PathBuf>,
    /// Largest encoded SQL result in bytes (JSON or Arrow); larger results are a 422.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_MAX_BYTES)]
    sql_max_bytes: usize,
    /// Largest value one SQL function or aggregate may build, in KiB (repeat, lpad,
    /// array_agg, string_agg, …); larger ones are a 422.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SQL_MAX_VALUE_KB)]
    sql_max_value_kb: usize,
    /// Searches with k > 100 served at once, and as many trajectory predictions; more are
    /// answered 429.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_SEARCH_CONCURRENCY)]
    search_concurrency: usize,
    /// Image and window downloads served at once; more are answered 429.
    #[arg(long, default_value_t = ServeConfig::DEFAULT_DOWNLOAD_CONCURRENCY)]
    download_concurrency: usize,
    /// Seconds between checks of the store for new embeddings (0: only POST /v1/admin/reload).
    #[arg(long, default_value_t = ServeConfig::DEFAULT_RELOAD_S)]
    reload_s: u64,
}

pub fn run(args: ServeArgs) -> anyhow::Result<ExitCode> {
    let runtime = tokio::runtime::Runtime::new()?;
    let (root, remote) = runtime.block_on(crate::commands::remote::pull_for_reading(
        &args.store,
        args.work_dir.as_deref(),
    ))?;
    let mut cfg = ServeConfig::new(root);
    cfg.addr = args.addr;
    cfg.default_model = args.model;
    cfg.token = args.token.filter(|t| !t.is_empty());
    cfg.index = match args.index {
        IndexArg::Exact => IndexKind::Exact,
        IndexArg::Hnsw => IndexKind::Hnsw,
    };
    cfg.max_body_bytes = args.max_body_bytes;
    cfg.concurrency = args.concurrency;
    cfg.request_timeout = Duration::from_secs(args.timeout_s);
    cfg.sql_row_limit = args.sql_row_limit;
    cfg.sql_timeout = Duration::from_secs(args.sql_timeout_s);
    cfg.sql_concurrency = args.sql_concurrency;
    if let Some(t) = args.sql_threads {
        cfg.sql_threads = t;
    }
    cfg.sql_memory_bytes = args.sql_memory_mb << 20;
    cfg.sql_spill_bytes = args.sql_spill_mb << 20;
    cfg.sql_spill_dir = args.sql_spill_dir;
    cfg.sql_max_bytes = args.sql_max_bytes;
    cfg.sql_value_bytes = args.sql_max_value_kb << 10;
    cfg.large_search_concurrency = args.search_concurrency;
    cfg.download_concurrency = args.download_concurrency;
    cfg.reload_interval = (args.reload_s > 0).then(|| Duration::from_secs(args.reload_s));
    let cfg = cfg.within_limits();
    runtime.block_on(async move {
        if let (Some((store, remote)), true) = (remote, args.pull_s > 0) {
            crate::commands::remote::keep_pulling(store, remote, Duration::from_secs(args.pull_s));
        }
        let server = mcrl_api::bind(cfg).await?;
        let addr = server.local_addr()?;
        eprintln!(
            "mcrl serve: listening on http://{addr}/ (page), http://{addr}/v1/openapi.json (API)"
        );
        server.run(std::future::pending()).await?;
        anyhow::Ok(())
    })?;
    Ok(ExitCode::SUCCESS)
}
