//! Apache DataFusion Ballista: `mcrl cluster scheduler` and `mcrl cluster executor` run a real
//! Ballista scheduler and executor (the `ballista-scheduler` and `ballista-executor` library
//! crates), and `mcrl sql --cluster df://HOST:PORT` runs a query on such a cluster with the
//! store's tables registered exactly as for a local query.
//!
//! Everything that links Ballista is behind the `ballista` cargo feature; without it the
//! arguments still parse and every entry point explains how to rebuild with the feature.
//! Both sides use Ballista's pull-staged scheduling: executors poll the scheduler for tasks, so
//! an executor needs one port (Arrow Flight, for results and shuffles) and the scheduler one.

use std::path::PathBuf;

use clap::{Args, Subcommand};

/// The Ballista cluster that `mcrl sql --cluster` talks to.
///
/// Start a scheduler, then one or more executors. Executors read the Parquet files themselves:
/// for a local store, run them on machines that see it at the same absolute path (one machine,
/// or a shared filesystem); for an s3://bucket/prefix store, give the scheduler and every
/// executor the same AWS_* variables (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION,
/// AWS_ENDPOINT_URL for S3-compatible servers). Example on one machine:
///
///   mcrl cluster scheduler --bind 127.0.0.1:50050 &
///
///   mcrl cluster executor --scheduler 127.0.0.1:50050 --bind 127.0.0.1:50051 &
///
///   mcrl sql "SELECT split, count(*) FROM triplets GROUP BY split" --store store/ --cluster df://127.0.0.1:50050
///
/// Needs mcrl built with `--features ballista`.
#[derive(Args)]
#[command(verbatim_doc_comment)]
#[cfg_attr(not(feature = "ballista"), allow(dead_code))]
pub struct ClusterArgs {
    #[command(subcommand)]
    command: ClusterCommand,
}

#[derive(Subcommand)]
#[cfg_attr(not(feature = "ballista"), allow(dead_code))]
enum ClusterCommand {
    /// Run a Ballista scheduler until interrupted (Ctrl-C or SIGTERM).
    Scheduler(SchedulerArgs),
    /// Run a Ballista executor that takes tasks from a scheduler until interrupted.
    Executor(ExecutorArgs),
}

#[derive(Args)]
#[cfg_attr(not(feature = "ballista"), allow(dead_code))]
struct SchedulerArgs {
    /// Address to listen on for clients and executors (gRPC and the /healthz and /readyz
    /// probes).
    #[arg(long, default_value = "127.0.0.1:50050")]
    bind: std::net::SocketAddr,
    /// Host name by which executors and clients reach this scheduler (default: the bind
    /// address, or localhost when binding to all interfaces).
    #[arg(long)]
    external_host: Option<String>,
}

#[derive(Args)]
#[cfg_attr(not(feature = "ballista"), allow(dead_code))]
struct ExecutorArgs {
    /// The scheduler to take tasks from, HOST:PORT (a df://HOST:PORT URL also works).
    #[arg(long)]
    scheduler: String,
    /// Address of this executor's Arrow Flight service, which serves query results and
    /// shuffle data to clients and other executors.
    #[arg(long, default_value = "127.0.0.1:50051")]
    bind: std::net::SocketAddr,
    /// Host name by which clients and other executors reach this executor (default: the bind
    /// address, or the address the scheduler sees when binding to all interfaces).
    #[arg(long)]
    external_host: Option<String>,
    /// Tasks run at once (default: the number of CPU cores).
    #[arg(long)]
    concurrent_tasks: Option<usize>,
    /// Folder for shuffle files (default: a temporary folder removed on exit).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Seconds to wait for the scheduler to accept connections before giving up.
    #[arg(long, default_value_t = 30)]
    wait_for_scheduler: u64,
}

/// How to get a binary that can talk to a cluster.
#[cfg(not(feature = "ballista"))]
const NOT_BUILT: &str = "this mcrl was built without Ballista support; rebuild it with \
    `cargo build --release --features ballista` (or `cargo install --path . --features ballista`)";

#[cfg(not(feature = "ballista"))]
pub fn run(_args: ClusterArgs) -> anyhow::Result<std::process::ExitCode> {
    anyhow::bail!("`mcrl cluster` needs Ballista: {NOT_BUILT}")
}

/// `mcrl sql --cluster` without the feature.
#[cfg(not(feature = "ballista"))]
pub fn query(
    cluster: &str,
    _store: &str,
    _sql: &str,
) -> anyhow::Result<(arrow::datatypes::SchemaRef, Vec<arrow::array::RecordBatch>)> {
    anyhow::bail!("--cluster {cluster} needs Ballista: {NOT_BUILT}")
}

#[cfg(feature = "ballista")]
pub use with_ballista::{query, run};

#[cfg(feature = "ballista")]
mod with_ballista {
    use std::net::SocketAddr;
    use std::process::ExitCode;
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    use anyhow::Context;
    use arrow::array::RecordBatch;
    use arrow::datatypes::SchemaRef;
    use ballista::prelude::SessionContextExt;
    use ballista_core::config::TaskSchedulingPolicy;
    use ballista_executor::executor_process::{start_executor_process, ExecutorProcessConfig};
    use ballista_scheduler::cluster::BallistaCluster;
    use ballista_scheduler::config::SchedulerConfig;
    use datafusion::execution::runtime_env::RuntimeEnvBuilder;
    use datafusion::execution::session_state::SessionStateBuilder;
    use datafusion::prelude::SessionContext;
    use mcrl_sql::object_stores::EnvObjectStores;
    use mcrl_store::{Store, StoreUrl};

    use super::{ClusterArgs, ClusterCommand, ExecutorArgs, SchedulerArgs};

    /// Ballista's scheduler binary runs its runtime with 32 MiB stacks (deep plans recurse).
    const STACK_BYTES: usize = 32 * 1024 * 1024;

    /// How long `mcrl sql --cluster` waits for the scheduler to accept a connection.
    const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

    pub fn run(args: ClusterArgs) -> anyhow::Result<ExitCode> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_stack_size(STACK_BYTES)
            .build()?;
        match args.command {
            ClusterCommand::Scheduler(args) => runtime.block_on(scheduler(args))?,
            ClusterCommand::Executor(args) => runtime.block_on(executor(args))?,
        }
        Ok(ExitCode::SUCCESS)
    }

    /// The host other processes should use for an address this process binds.
    fn advertised(bind: &SocketAddr, external: &Option<String>) -> Option<String> {
        external
            .clone()
            .or_else(|| (!bind.ip().is_unspecified()).then(|| bind.ip().to_string()))
    }

    async fn scheduler(args: SchedulerArgs) -> anyhow::Result<()> {
        let host = advertised(&args.bind, &args.external_host).unwrap_or("localhost".into());
        // Plans list the store's files: an s3:// store is reached with this process's AWS_*
        // variables, through the same object-store registry as the executors'.
        let registry = Arc::new(EnvObjectStores::default());
        let session_builder: ballista_scheduler::SessionBuilder = Arc::new(move |config| {
            let state = ballista_core::utils::default_session_builder(config)?;
            let runtime = RuntimeEnvBuilder::new()
                .with_object_store_registry(registry.clone())
                .build_arc()?;
            Ok(SessionStateBuilder::new_from_existing(state)
                .with_runtime_env(runtime)
                .build())
        });
        let config = SchedulerConfig::default()
            .with_hostname(host)
            .with_port(args.bind.port())
            .with_scheduler_policy(TaskSchedulingPolicy::PullStaged)
            .with_override_session_builder(session_builder);
        let cluster = BallistaCluster::new_from_config(&config)
            .await
            .context("cannot set up the Ballista scheduler state")?;
        eprintln!(
            "Ballista scheduler on {} (clients: mcrl sql --cluster df://{})",
            args.bind, args.bind
        );
        let server = ballista_scheduler::scheduler_process::start_server(
            cluster,
            args.bind,
            Arc::new(config),
        );
        tokio::select! {
            result = server => result.with_context(|| {
                format!("the Ballista scheduler on {} stopped", args.bind)
            }),
            _ = shutdown_signal() => Ok(()),
        }
    }

    /// Ctrl-C or SIGTERM.
    async fn shutdown_signal() {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = async {
                match term.as_mut() {
                    Some(term) => { term.recv().await; }
                    None => std::future::pending::<()>().await,
                }
            } => {}
        }
    }

    async fn executor(args: ExecutorArgs) -> anyhow::Result<()> {
        let (host, port) = host_port(&args.scheduler)?;
        let started = Instant::now();
        let wait = Duration::from_secs(args.wait_for_scheduler);
        loop {
            match reach(&host, port).await {
                Ok(()) => break,
                Err(e) if started.elapsed() >= wait => {
                    return Err(e.context(format!(
                        "cannot reach the Ballista scheduler at {}:{port} within {} s; start \
                         one with `mcrl cluster scheduler --bind {}:{port}`",
                        host, args.wait_for_scheduler, host
                    )))
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        }
        // Keep the default work folder for the life of the process (Ballista would otherwise
        // name a temporary folder and delete it straight away).
        let temp;
        let work_dir = match &args.work_dir {
            Some(dir) => {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("cannot create {}", dir.display()))?;
                dir.clone()
            }
            None => {
                temp = tempfile::Builder::new()
                    .prefix("mcrl-executor-")
                    .tempdir()
                    .context("cannot create a work folder for the executor")?;
                temp.path().to_path_buf()
            }
        };
        let work_dir = work_dir
            .to_str()
            .with_context(|| format!("the work folder {} is not UTF-8", work_dir.display()))?
            .to_string();
        let config = ExecutorProcessConfig {
            bind_host: args.bind.ip().to_string(),
            external_host: advertised(&args.bind, &args.external_host),
            port: args.bind.port(),
            // Only used for push-staged scheduling; pull-staged executors bind no gRPC port.
            grpc_port: args.bind.port().wrapping_add(1),
            scheduler_host: host.clone(),
            scheduler_port: port,
            vcores: args.concurrent_tasks.unwrap_or(0),
            task_scheduling_policy: TaskSchedulingPolicy::PullStaged,
            work_dir: Some(work_dir.clone()),
            override_runtime_producer: Some(runtime_producer(&work_dir)),
            ..ExecutorProcessConfig::default()
        };
        eprintln!(
            "Ballista executor on {} for the scheduler at {host}:{port} (work folder {work_dir})",
            args.bind
        );
        start_executor_process(Arc::new(config))
            .await
            .with_context(|| {
                format!(
                    "the Ballista executor on {} (scheduler {host}:{port}) stopped",
                    args.bind
                )
            })
    }

    /// Task runtimes of an executor: spill files in its work folder, and object stores from
    /// the environment (an s3:// store with this process's AWS_* variables; one client per
    /// bucket for the life of the executor).
    fn runtime_producer(work_dir: &str) -> ballista_core::RuntimeProducer {
        let registry = Arc::new(EnvObjectStores::default());
        let work_dir = work_dir.to_string();
        Arc::new(move |_config| {
            RuntimeEnvBuilder::new()
                .with_temp_file_path(work_dir.clone())
                .with_object_store_registry(registry.clone())
                .build_arc()
        })
    }

    /// `HOST:PORT` or `df://HOST:PORT`.
    fn host_port(address: &str) -> anyhow::Result<(String, u16)> {
        let rest = address.strip_prefix("df://").unwrap_or(address);
        let rest = rest.trim_end_matches('/');
        let (host, port) = rest.rsplit_once(':').with_context(|| {
            format!("the scheduler address {address} has no port; give it as HOST:PORT")
        })?;
        let port = port
            .parse::<u16>()
            .with_context(|| format!("the scheduler address {address} has no valid port number"))?;
        let host = host.trim_start_matches('[').trim_end_matches(']');
        anyhow::ensure!(
            !host.is_empty(),
            "the scheduler address {address} has no host name"
        );
        Ok((host.to_string(), port))
    }

    /// One TCP connection to `host:port`, with a timeout.
    async fn reach(host: &str, port: u16) -> anyhow::Result<()> {
        match tokio::time::timeout(
            CONNECT_TIMEOUT,
            tokio::net::TcpStream::connect((host, port)),
        )
        .await
        {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(e)) => Err(anyhow::Error::new(e)),
            Err(_) => anyhow::bail!("no answer within {} s", CONNECT_TIMEOUT.as_secs()),
        }
    }

    /// The status of the scheduler's `GET /readyz` (200 once an executor has registered, 503
    /// before), or None when it does not answer HTTP on its port.
    async fn readyz(host: &str, port: u16) -> Option<u16> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let exchange = async {
            let mut stream = tokio::net::TcpStream::connect((host, port)).await.ok()?;
            let request =
                format!("GET /readyz HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n");
            stream.write_all(request.as_bytes()).await.ok()?;
            let mut head = [0u8; 64];
            let n = stream.read(&mut head).await.ok()?;
            let text = String::from_utf8_lossy(&head[..n]).to_string();
            let mut words = text.split_whitespace();
            if !words.next()?.starts_with("HTTP/") {
                return None;
            }
            words.next()?.parse().ok()
        };
        tokio::time::timeout(CONNECT_TIMEOUT, exchange)
            .await
            .ok()
            .flatten()
    }

    /// Runs one query on the cluster at `cluster` (`df://HOST:PORT`) over the store `store`:
    /// a local folder, whose tables are registered by absolute path so that executors on the
    /// same machine or a shared filesystem read the same files, or an `s3://` prefix, which
    /// the scheduler and executors reach with their own `AWS_*` variables.
    pub fn query(
        cluster: &str,
        store: &str,
        sql: &str,
    ) -> anyhow::Result<(SchemaRef, Vec<RecordBatch>)> {
        anyhow::ensure!(
            cluster.starts_with("df://"),
            "--cluster {cluster} is not a Ballista scheduler URL; give it as df://HOST:PORT"
        );
        if let StoreUrl::Local(root) = StoreUrl::parse(store)? {
            Store::open_existing(&root)?;
        }
        let (host, port) = host_port(cluster)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_stack_size(STACK_BYTES)
            .build()?;
        runtime.block_on(async {
            reach(&host, port).await.with_context(|| {
                format!(
                    "cannot reach the Ballista scheduler at {cluster} (start one with \
                     `mcrl cluster scheduler --bind {host}:{port}`)"
                )
            })?;
            // Without an executor a job waits in the scheduler's queue for ever.
            if readyz(&host, port).await == Some(503) {
                anyhow::bail!(
                    "the Ballista scheduler at {cluster} has no executor registered; start one \
                     with `mcrl cluster executor --scheduler {host}:{port}`"
                );
            }
            let ctx = SessionContext::remote(cluster)
                .await
                .with_context(|| format!("cannot open a Ballista session on {cluster}"))?;
            mcrl_sql::register_store_tables(&ctx, store)?;
            let df = ctx.sql(sql).await?;
            let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
            let batches = df.collect().await.with_context(|| {
                format!("the query failed on the Ballista cluster at {cluster}")
            })?;
            Ok((schema, batches))
        })
    }

    #[cfg(test)]
    mod tests {
        use super::host_port;

        #[test]
        fn scheduler_addresses() {
            assert_eq!(
                host_port("df://127.0.0.1:50050").unwrap(),
                ("127.0.0.1".to_string(), 50050)
            );
            assert_eq!(
                host_port("sched.local:7000/").unwrap(),
                ("sched.local".to_string(), 7000)
            );
            assert_eq!(host_port("[::1]:1").unwrap(), ("::1".to_string(), 1));
            assert!(host_port("df://host").is_err());
            assert!(host_port(":80").is_err());
            assert!(host_port("df://host:http").is_err());
        }
    }
}
