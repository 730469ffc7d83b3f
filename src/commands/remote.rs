//! `--store` for every command: a local folder, a `file://` URL or `s3://bucket/prefix`.
//!
//! Commands work on a local folder. For an `s3://` store that folder is a work folder
//! (`--work-dir`, else a cache folder named after the URL): ingest pulls the remote catalog
//! into it first (so unchanged logs are skipped) and pushes every log it ingested; readers
//! (serve, train, embed, eval) pull every table first, and train/embed/eval push the model's
//! folder and the embeddings of the logs they wrote back when they finish. `mcrl sql` queries
//! the bucket directly.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use mcrl_ingest::{IngestSummary, LogStatus};
use mcrl_schemas::tables::{FRAMES, LOGS, TRIPLETS};
use mcrl_store::{PublishedFiles, Remote, Store, StoreUrl};
use mcrl_store::{ALL_TABLES, STALE_STAGING_AGE};

/// The store an ingest writes to, with the bucket it mirrors when `--store` is `s3://`.
pub struct Ingesting {
    pub store: Store,
    /// For an `s3://` store: the sizes of the published frames and triplets in the bucket, which
    /// ingest checks a log against before it skips it (the work folder holds only the catalog).
    pub published: Option<Arc<PublishedFiles>>,
    remote: Option<(Remote, tokio::runtime::Runtime)>,
    url: String,
}

impl Ingesting {
    /// Opens the local store or work folder; for a remote store, sweeps stale staging keys and
    /// pulls the remote catalog so that logs already in the bucket are skipped.
    pub fn open(url: &str, work_dir: Option<&Path>) -> anyhow::Result<Ingesting> {
        let (store, remote) = mcrl_store::prepare_local(url, work_dir)?;
        let mut published = None;
        let remote = match remote {
            None => None,
            Some(remote) => {
                let runtime = tokio::runtime::Runtime::new()?;
                let sizes = runtime
                    .block_on(async {
                        remote.clean_stale_staging(STALE_STAGING_AGE).await?;
                        remote.pull(&store, &[LOGS]).await?;
                        let mut sizes = HashMap::new();
                        for table in [FRAMES, TRIPLETS] {
                            for (rel, meta) in remote.list(table).await? {
                                sizes.insert(rel, meta.size);
                            }
                        }
                        Ok::<_, mcrl_store::StoreError>(sizes)
                    })
                    .with_context(|| {
                        format!(
                            "cannot read the catalog of {url} into {}",
                            store.root().display()
                        )
                    })?;
                published = Some(Arc::new(PublishedFiles::new(sizes)));
                Some((remote, runtime))
            }
        };
        Ok(Ingesting {
            store,
            published,
            remote,
            url: url.to_string(),
        })
    }

    /// Pushes every log the ingest published to the bucket (catalog row last). A log whose
    /// upload fails is reported as failed; the next ingest redoes it.
    pub fn finish(&self, mut summary: IngestSummary) -> IngestSummary {
        let Some((remote, runtime)) = &self.remote else {
            return summary;
        };
        summary.store = self.url.clone();
        for log in &mut summary.logs {
            if log.status != LogStatus::Ingested {
                continue;
            }
            let pushed = runtime.block_on(remote.push_log(&self.store, &log.log_id));
            if let (Ok(_), Some(published)) = (&pushed, &self.published) {
                if let Ok(Some(entry)) = self.store.catalog_entry(&log.log_id) {
                    published.record(&entry);
                }
            }
            if let Err(e) = pushed {
                log.status = LogStatus::Failed;
                log.error = Some(format!(
                    "ingested into {} but not uploaded to {}: {e}",
                    self.store.root().display(),
                    self.url
                ));
                summary.ingested -= 1;
                summary.failed += 1;
            }
        }
        summary
    }
}

/// The local folder a reader works on: `url` itself, or for an `s3://` store a work folder into
/// which every table has been pulled (returned with the remote to pull from again).
pub async fn pull_for_reading(
    url: &str,
    work_dir: Option<&Path>,
) -> anyhow::Result<(PathBuf, Option<(Store, Remote)>)> {
    match StoreUrl::parse(url)? {
        StoreUrl::Local(path) => Ok((path, None)),
        _ => {
            let (store, remote) = mcrl_store::prepare_local(url, work_dir)?;
            let remote = remote.context("an s3:// store has a remote")?;
            let report = remote
                .pull(&store, &ALL_TABLES)
                .await
                .with_context(|| format!("cannot pull {url} into {}", store.root().display()))?;
            tracing::info!(
                "pulled {url} into {}: {} files downloaded ({:.1} MB), {} unchanged, {} removed",
                store.root().display(),
                report.downloaded,
                report.bytes as f64 / 1e6,
                report.unchanged,
                report.removed
            );
            Ok((store.root().to_path_buf(), Some((store, remote))))
        }
    }
}

/// Pulls again every `every` (new embeddings, new logs) until the process ends.
pub fn keep_pulling(store: Store, remote: Remote, every: Duration) {
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(every).await;
            if let Err(e) = remote.pull(&store, &ALL_TABLES).await {
                tracing::warn!("cannot refresh the local copy of {}: {e}", remote.url());
            }
        }
    });
}

/// Runs one query: on the local folder, or directly on the bucket of an `s3://` store, with
/// the tables registered by [`mcrl_sql::register_store_tables`] (as `/v1/sql` and the
/// Ballista client do).
pub async fn query(url: &str, sql: &str) -> anyhow::Result<(SchemaRef, Vec<RecordBatch>)> {
    if let StoreUrl::Local(path) = StoreUrl::parse(url)? {
        // A typo in --store is an error here, not an empty store.
        Store::open_existing(path)?;
    }
    Ok(mcrl_sql::query_store(url, sql).await?)
}

/// A local copy of the store for the training commands (train, embed, eval), which are
/// synchronous: for an `s3://` store every table is pulled into the work folder on open, and
/// [`Mirrored::push_model`] sends a trained model folder and its embeddings back.
#[cfg(feature = "torch")]
pub struct Mirrored {
    root: PathBuf,
    remote: Option<(Store, Remote, tokio::runtime::Runtime)>,
}

#[cfg(feature = "torch")]
impl Mirrored {
    /// Opens a local store as it is, or pulls an `s3://` store into its work folder. Call it
    /// outside any tokio runtime.
    pub fn open(url: &str, work_dir: Option<&Path>) -> anyhow::Result<Mirrored> {
        let runtime = tokio::runtime::Runtime::new()?;
        let (root, remote) = runtime.block_on(pull_for_reading(url, work_dir))?;
        Ok(Mirrored {
            root,
            remote: remote.map(|(store, remote)| (store, remote, runtime)),
        })
    }

    /// The local folder to read and write.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Pushes `models/<model_id>/` to the bucket (through a temporary prefix; old keys of the
    /// model go last). A no-op for a local store.
    pub fn push_model(&self, model_id: &str) -> anyhow::Result<()> {
        let Some((store, remote, runtime)) = &self.remote else {
            return Ok(());
        };
        runtime
            .block_on(async {
                if store.model_dir(model_id).is_dir() {
                    remote.push_model(store, model_id).await?;
                }
                anyhow::Ok(())
            })
            .with_context(|| format!("cannot upload model {model_id} to {}", remote.url()))
    }

    /// Pushes the embeddings of `model_id` for `logs` (each log's folder replaced whole; a log
    /// without local embeddings loses its remote ones). A no-op for a local store.
    pub fn push_embeddings(&self, model_id: &str, logs: &[String]) -> anyhow::Result<()> {
        let Some((store, remote, runtime)) = &self.remote else {
            return Ok(());
        };
        runtime
            .block_on(remote.push_embeddings(store, model_id, logs))
            .with_context(|| {
                format!(
                    "cannot upload the embeddings of {model_id} to {}",
                    remote.url()
                )
            })?;
        Ok(())
    }
}
