//! The server's shared state (one struct behind an `Arc`): configuration, the current catalog
//! (swapped whole on reload), metrics, encoders, admission gates and the SQL runtime; plus the
//! background reload poller.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use crate::catalog::Catalog;
use crate::encoder::Encoders;
use crate::error::ApiError;
use crate::limits::{Limits, SqlRuntime};
use crate::metrics::Metrics;
use crate::ServeConfig;

/// Cheap-to-clone handle on the shared state.
#[derive(Clone)]
pub struct AppState(Arc<Inner>);

pub struct Inner {
    pub cfg: ServeConfig,
    catalog: RwLock<Arc<Catalog>>,
    pub metrics: Metrics,
    pub encoders: Encoders,
    pub limits: Limits,
    /// Resident memory right after the first load (code, libraries, the index): the base of
    /// the memory bound.
    pub base_rss: usize,
    /// DataFusion's own threads (see [`SqlRuntime`]).
    pub sql_runtime: SqlRuntime,
    generation: AtomicU64,
    reload_lock: tokio::sync::Mutex<()>,
}

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

impl AppState {
    /// Loads the store (blocking) and builds the state.
    pub fn load(cfg: ServeConfig) -> Result<Self, ApiError> {
        if !cfg.store.is_dir() {
            return Err(ApiError::Store(format!(
                "store root {} is not a folder",
                cfg.store.display()
            )));
        }
        let catalog = Catalog::load(&cfg.store, cfg.index, cfg.default_model.as_deref(), 1)?;
        warn_damaged(&catalog);
        let base_rss = crate::limits::rss_bytes().unwrap_or(0);
        Ok(Self(Arc::new(Inner {
            base_rss,
            encoders: Encoders::new(cfg.store.clone()),
            limits: Limits::new(&cfg),
            sql_runtime: SqlRuntime::new(cfg.sql_threads)?,
            cfg,
            catalog: RwLock::new(Arc::new(catalog)),
            metrics: Metrics::default(),
            generation: AtomicU64::new(1),
            reload_lock: tokio::sync::Mutex::new(()),
        })))
    }

    /// What this process's resident memory stays under: the base (with the index), a second
    /// index while a reload builds it, and what the request limits allow.
    pub fn memory_bound(&self) -> usize {
        self.base_rss
            + crate::limits::index_bytes(&self.catalog())
            + crate::limits::request_memory_bound(&self.cfg)
    }

    /// The current catalog; a request keeps using the one it got even if a reload swaps in a
    /// new one meanwhile.
    pub fn catalog(&self) -> Arc<Catalog> {
        match self.catalog.read() {
            Ok(c) => c.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    /// Rebuilds the catalog off to the side and swaps it in. Concurrent reloads are serialised.
    pub async fn reload(&self) -> Result<Arc<Catalog>, ApiError> {
        let _guard = self.reload_lock.lock().await;
        let generation = self.generation.load(Ordering::SeqCst) + 1;
        let this = self.clone();
        let built = tokio::task::spawn_blocking(move || {
            Catalog::reload(
                &this.catalog(),
                &this.cfg.store,
                this.cfg.index,
                this.cfg.default_model.as_deref(),
                generation,
            )
        })
        .await?;
        match built {
            Ok(c) => {
                warn_damaged(&c);
                let c = Arc::new(c);
                self.generation.store(generation, Ordering::SeqCst);
                match self.catalog.write() {
                    Ok(mut g) => *g = c.clone(),
                    Err(p) => *p.into_inner() = c.clone(),
                }
                self.metrics.reload(true);
                tracing::info!(generation, models = c.models.len(), "index reloaded");
                Ok(c)
            }
            Err(e) => {
                self.metrics.reload(false);
                tracing::warn!(error = %e, "index reload failed; keeping the current index");
                Err(ApiError::Unavailable(format!(
                    "reload failed, the current index stays in service: {e}"
                )))
            }
        }
    }

    /// Polls the store's fingerprint every `cfg.reload_interval` and reloads when it changed
    /// (a failed reload, e.g. of a half-written file, is retried at the next poll).
    pub async fn watch(self) {
        let Some(every) = self.cfg.reload_interval else {
            return;
        };
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await;
        loop {
            tick.tick().await;
            let root = self.cfg.store.clone();
            let Ok(now) =
                tokio::task::spawn_blocking(move || crate::store::fingerprint(&root)).await
            else {
                continue;
            };
            if now != self.catalog().fingerprint {
                let _ = self.reload().await;
            }
        }
    }
}

/// Logs each damaged file a load left out (also in `/healthz` and `/metrics`).
fn warn_damaged(catalog: &Catalog) {
    for d in &catalog.damaged {
        tracing::warn!(
            log = %d.log_id,
            file = %d.file,
            left_out = %d.left_out,
            "damaged file left out of the index: {}; `mcrl verify --repair` re-ingests or quarantines it",
            d.problem
        );
    }
}
