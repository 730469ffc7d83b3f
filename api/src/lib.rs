//! `mcrl serve`: cross-modal kNN retrieval (locomotion → scene and back) and read-only SQL
//! over the store, over HTTP (axum on tokio), with a small page at `/` to look at results.
//!
//! Layout: `mcrl_search` is the exact/HNSW vector search; `catalog` the loaded, immutable view
//! of the store (swapped whole on reload); `store` all Parquet access; `sql` the read-only SQL
//! gate; `requests` and `responses` the types of the API; `handlers` (and `predict`,
//! `segmentation`) the endpoints; `openapi` the description derived from those types;
//! [`ApiError`] the one error type and its HTTP mapping. Modules are private: other crates
//! use what is re-exported here. The CLI builds a [`ServeConfig`] and calls [`serve`]; tests
//! use [`bind`] or [`router`].

mod catalog;
mod encoder;
mod error;
mod handlers;
mod limits;
mod metrics;
mod openapi;
mod predict;
mod requests;
mod responses;
mod segmentation;
mod sql;
mod state;
mod store;
mod util;

use mcrl_search as search;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use axum::error_handling::HandleErrorLayer;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{BoxError, Router};
use tower::ServiceBuilder;

pub use catalog::IndexKind;
pub use error::ApiError;
pub use state::AppState;

/// Everything `mcrl serve` can be told (clap-free; the CLI maps its flags onto this).
#[derive(Clone, Debug)]
pub struct ServeConfig {
    pub store: PathBuf,
    pub addr: SocketAddr,
    /// Model used when a request names none (default: the newest, by file modification time).
    pub default_model: Option<String>,
    /// Bearer token required on every endpoint but `/healthz`.
    pub token: Option<String>,
    pub max_body_bytes: usize,
    pub request_timeout: Duration,
    /// Requests served at once; more wait in line (and time out after `request_timeout`).
    pub concurrency: usize,
    pub sql_row_limit: usize,
    /// Covers parse, plan, execution and encoding of one query.
    pub sql_timeout: Duration,
    /// SQL queries run at once; more get 429.
    pub sql_concurrency: usize,
    /// Threads of the SQL runtime (= partitions of a query).
    pub sql_threads: usize,
    /// Working memory (DataFusion memory pool) of one query.
    pub sql_memory_bytes: usize,
    /// Spill files of one query (0: operators that cannot stay in memory fail instead).
    pub sql_spill_bytes: u64,
    /// Where spill files go (`None`: the system's temporary folder).
    pub sql_spill_dir: Option<PathBuf>,
    /// Largest encoded SQL result.
    pub sql_max_bytes: usize,
    /// Largest value a SQL function or aggregate may build.
    pub sql_value_bytes: usize,
    /// Rows per batch inside DataFusion.
    pub sql_batch_rows: usize,
    /// Searches with k > 100 served at once; more get 429.
    pub large_search_concurrency: usize,
    /// Image and window downloads served at once; more get 429.
    pub download_concurrency: usize,
    pub index: IndexKind,
    /// How often the store is polled for new embeddings (`None`: only `/v1/admin/reload`).
    pub reload_interval: Option<Duration>,
}

impl ServeConfig {
    pub const DEFAULT_ADDR: &'static str = "127.0.0.1:8080";
    pub const DEFAULT_MAX_BODY_BYTES: usize = 2 << 20;
    pub const DEFAULT_TIMEOUT_S: u64 = 30;
    pub const DEFAULT_CONCURRENCY: usize = 32;
    pub const DEFAULT_SQL_ROW_LIMIT: usize = 10_000;
    pub const DEFAULT_SQL_TIMEOUT_S: u64 = 10;
    pub const DEFAULT_SQL_CONCURRENCY: usize = 2;
    pub const DEFAULT_SQL_MEMORY_MB: usize = 512;
    pub const DEFAULT_SQL_SPILL_MB: u64 = 2048;
    pub const DEFAULT_SQL_MAX_BYTES: usize = 64 << 20;
    pub const DEFAULT_SQL_MAX_VALUE_KB: usize = 256;
    pub const DEFAULT_SQL_BATCH_ROWS: usize = 256;
    pub const DEFAULT_SEARCH_CONCURRENCY: usize = 4;
    pub const DEFAULT_DOWNLOAD_CONCURRENCY: usize = 8;
    /// Seconds between polls of the store (0: only `POST /v1/admin/reload`).
    pub const DEFAULT_RELOAD_S: u64 = 5;
    /// Smallest working memory of one query: below it DataFusion cannot plan a scan.
    pub const MIN_SQL_MEMORY_MB: usize = 16;
    /// Smallest SQL result cap: the JSON head of an empty result must fit.
    pub const MIN_SQL_MAX_BYTES: usize = 1024;
    /// A query must be able to answer its own 408 before the request's limit answers 503.
    pub const SQL_TIMEOUT_MARGIN: Duration = Duration::from_secs(5);

    /// Defaults for everything but the store root.
    pub fn new(store: impl Into<PathBuf>) -> Self {
        Self {
            store: store.into(),
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            default_model: None,
            token: None,
            max_body_bytes: Self::DEFAULT_MAX_BODY_BYTES,
            request_timeout: Duration::from_secs(Self::DEFAULT_TIMEOUT_S),
            concurrency: Self::DEFAULT_CONCURRENCY,
            sql_row_limit: Self::DEFAULT_SQL_ROW_LIMIT,
            sql_timeout: Duration::from_secs(Self::DEFAULT_SQL_TIMEOUT_S),
            sql_concurrency: Self::DEFAULT_SQL_CONCURRENCY,
            sql_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            sql_memory_bytes: Self::DEFAULT_SQL_MEMORY_MB << 20,
            sql_spill_bytes: Self::DEFAULT_SQL_SPILL_MB << 20,
            sql_spill_dir: None,
            sql_max_bytes: Self::DEFAULT_SQL_MAX_BYTES,
            sql_value_bytes: Self::DEFAULT_SQL_MAX_VALUE_KB << 10,
            sql_batch_rows: Self::DEFAULT_SQL_BATCH_ROWS,
            large_search_concurrency: Self::DEFAULT_SEARCH_CONCURRENCY,
            download_concurrency: Self::DEFAULT_DOWNLOAD_CONCURRENCY,
            index: IndexKind::Exact,
            reload_interval: Some(Duration::from_secs(Self::DEFAULT_RELOAD_S)),
        }
    }

    /// Raises every limit to the least that works: one request, thread or query at a time,
    /// one second, [`Self::MIN_SQL_MEMORY_MB`], [`Self::MIN_SQL_MAX_BYTES`], 1 KiB per value,
    /// and a request time limit that leaves a query [`Self::SQL_TIMEOUT_MARGIN`] to answer
    /// its own 408.
    pub fn within_limits(mut self) -> Self {
        let second = Duration::from_secs(1);
        self.concurrency = self.concurrency.max(1);
        self.sql_timeout = self.sql_timeout.max(second);
        self.request_timeout = self
            .request_timeout
            .max(second)
            .max(self.sql_timeout + Self::SQL_TIMEOUT_MARGIN);
        self.sql_concurrency = self.sql_concurrency.max(1);
        self.sql_threads = self.sql_threads.max(1);
        self.sql_memory_bytes = self.sql_memory_bytes.max(Self::MIN_SQL_MEMORY_MB << 20);
        self.sql_max_bytes = self.sql_max_bytes.max(Self::MIN_SQL_MAX_BYTES);
        self.sql_value_bytes = self.sql_value_bytes.max(1 << 10);
        self.large_search_concurrency = self.large_search_concurrency.max(1);
        self.download_concurrency = self.download_concurrency.max(1);
        self
    }
}

/// The application's routes, with auth, metrics, body limit, timeout and concurrency limit.
/// `/healthz` stays outside the concurrency limit, so that it answers however busy the rest is.
pub fn router(state: AppState) -> Router {
    let cfg = &state.cfg;
    let health = Router::new()
        .route("/healthz", get(handlers::healthz))
        .route_layer(middleware::from_fn_with_state(state.clone(), track))
        .method_not_allowed_fallback(handlers::method_not_allowed);
    let api = Router::new()
        .route("/", get(handlers::index_page))
        .route("/metrics", get(handlers::metrics))
        .route("/v1/openapi.json", get(handlers::openapi))
        .route("/v1/models", get(handlers::models))
        .route("/v1/search/scenes", post(handlers::search_scenes))
        .route("/v1/search/locomotion", post(handlers::search_locomotion))
        .route("/v1/triplets", get(handlers::list_triplets))
        .route("/v1/triplets/{id}", get(handlers::get_triplet))
        .route("/v1/triplets/{id}/image", get(handlers::get_image))
        .route("/v1/sql", post(handlers::sql))
        .route("/v1/admin/reload", post(handlers::reload))
        .route("/v1/predict/trajectory", post(predict::predict_trajectory))
        .route("/v1/dynamics/models", get(predict::list_models))
        .route("/v1/segmentation/models", get(segmentation::list_models))
        .route(
            "/v1/segmentation/{model}/examples/{sequence}/{name}/{kind}",
            get(segmentation::get_example),
        )
        .route_layer(middleware::from_fn_with_state(state.clone(), track))
        .fallback(handlers::not_found)
        .method_not_allowed_fallback(handlers::method_not_allowed);
    api.layer(middleware::from_fn_with_state(state.clone(), auth))
        .layer(
            ServiceBuilder::new()
                .layer(HandleErrorLayer::new(overloaded))
                .timeout(cfg.request_timeout)
                .layer(tower::limit::GlobalConcurrencyLimitLayer::new(
                    cfg.concurrency.max(1),
                )),
        )
        .layer(DefaultBodyLimit::max(cfg.max_body_bytes))
        .merge(health)
        .with_state(state)
}

async fn overloaded(e: BoxError) -> ApiError {
    if e.is::<tower::timeout::error::Elapsed>() {
        ApiError::Unavailable("the request took too long and was cancelled".into())
    } else {
        ApiError::Unavailable(format!("server unavailable: {e}"))
    }
}

/// Records count and latency per matched route.
async fn track(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let method = req.method().to_string();
    let t0 = Instant::now();
    let resp = next.run(req).await;
    st.metrics
        .observe(&route, &method, resp.status().as_u16(), t0.elapsed());
    resp
}

const TOKEN_COOKIE: &str = "mcrl_token";

/// Constant-time comparison, so the token cannot be guessed byte by byte from timings.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Bearer-token check (everything but `/healthz`). Browsers can open `/?token=…` once: the
/// page then gets an HttpOnly cookie that its own fetches and `<img>` loads carry.
async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let Some(token) = st.cfg.token.clone() else {
        return next.run(req).await;
    };
    if req.uri().path() == "/healthz" {
        return next.run(req).await;
    }
    let t = token.as_bytes();
    let headers = req.headers();
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .is_some_and(|v| same(v.trim().as_bytes(), t));
    let cookie = headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().strip_prefix(TOKEN_COOKIE)?.strip_prefix('='))
        .any(|v| same(v.as_bytes(), t));
    if bearer || cookie {
        return next.run(req).await;
    }
    let query_token = (req.uri().path() == "/")
        .then(|| req.uri().query())
        .flatten()
        .into_iter()
        .flat_map(|q| q.split('&'))
        .filter_map(|kv| kv.strip_prefix("token="))
        .any(|v| same(v.as_bytes(), t));
    if query_token {
        let mut resp = next.run(req).await;
        let cookie = format!("{TOKEN_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/");
        if let Ok(v) = header::HeaderValue::from_str(&cookie) {
            resp.headers_mut().insert(header::SET_COOKIE, v);
        }
        return resp;
    }
    ApiError::Unauthorized.into_response()
}

/// A bound, loaded server that has not started serving yet.
pub struct Server {
    listener: tokio::net::TcpListener,
    state: AppState,
}

impl Server {
    pub fn local_addr(&self) -> Result<SocketAddr, ApiError> {
        Ok(self.listener.local_addr()?)
    }

    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serves until `shutdown` resolves or the process gets SIGTERM / ctrl-c, then lets the
    /// requests in flight finish.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ApiError> {
        let watcher = tokio::spawn(self.state.clone().watch());
        let app = router(self.state.clone());
        let result = axum::serve(self.listener, app)
            .with_graceful_shutdown(async move {
                tokio::select! {
                    _ = shutdown => {},
                    _ = signal() => tracing::info!("signal received, shutting down"),
                }
            })
            .await;
        watcher.abort();
        Ok(result?)
    }
}

async fn signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

/// Loads the store and binds the address (port 0 picks a free one; see
/// [`Server::local_addr`]).
pub async fn bind(cfg: ServeConfig) -> Result<Server, ApiError> {
    let addr = cfg.addr;
    let state = util::blocking(move || AppState::load(cfg)).await?;
    let listener = tokio::net::TcpListener::bind(addr).await?;
    Ok(Server { listener, state })
}

/// `mcrl serve`: load, bind, serve until `shutdown` (or SIGTERM / ctrl-c).
pub async fn serve(
    cfg: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ApiError> {
    let server = bind(cfg).await?;
    tracing::info!(addr = %server.local_addr()?, "mcrl serve listening");
    server.run(shutdown).await
}
