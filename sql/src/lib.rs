//! SQL over the store with DataFusion: `logs`, `frames`, `triplets` and `embeddings` are
//! registered as Hive-partitioned listing tables with the contract's schemas, so a query works
//! on an empty store and partition keys (`split`, `log`, `model`) are ordinary columns.
//!
//! [`register_store_tables`] is the one registration: `mcrl sql` (in process and on a
//! Ballista cluster), the server's `/v1/sql` and anything else that queries the store call it,
//! so every entry point sees the same tables with the same schemas, whether the store is a
//! local folder or an `s3://` prefix.
//!
//! This is a crate of its own, beside `mcrl-store` rather than inside it, so that the crates
//! that only write and read the store's files (ingest above all) neither wait for DataFusion to
//! compile nor link it.
//!
//! DataFusion's read errors do not say which file they come from ("Parquet error: Invalid
//! Parquet file. Corrupt footer"). A query that fails while reading is therefore followed by a
//! check of the store's files ([`damaged_files_note`], `mcrl verify`'s footer check, and its
//! checksums on stores small enough), and the error names the damaged files it found.

use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, SchemaRef};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{
    ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl,
};
use datafusion::error::DataFusionError;
use datafusion::prelude::{SessionConfig, SessionContext};
use mcrl_schemas::tables::{
    embeddings_schema, frames_schema, logs_schema, triplets_schema, EMBEDDINGS, FRAMES, LOGS,
    PART_LOG, PART_MODEL, PART_SPLIT, TRIPLETS,
};
use mcrl_store::{verify, Level};
use mcrl_store::{Remote, Store, StoreError, StoreUrl};

pub mod object_stores;

/// What registering or querying the store's tables can fail with.
#[derive(Debug, thiserror::Error)]
pub enum SqlError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("SQL error: {0}")]
    DataFusion(#[from] DataFusionError),
    /// A query failed while reading, and the store holds damaged files (named in `note`).
    /// `error` is not the error's `source`, so that a chain printer does not repeat it after
    /// the note.
    #[error("SQL error: {error}; {note}")]
    Damaged {
        error: DataFusionError,
        note: String,
    },
}

/// Stores whose tables hold at most this many bytes have their checksums checked too when a
/// query fails and the footers are sound (a flipped byte inside a data page).
pub const DIAGNOSE_HASH_LIMIT: u64 = 1 << 30;

/// Whether a failed query may have failed on a damaged file (not on its own text or plan).
pub fn is_read_error(e: &DataFusionError) -> bool {
    !matches!(
        e.find_root(),
        DataFusionError::SQL(..)
            | DataFusionError::Plan(_)
            | DataFusionError::SchemaError(..)
            | DataFusionError::NotImplemented(_)
            | DataFusionError::ResourcesExhausted(_)
            | DataFusionError::Configuration(_)
    )
}

/// After a query failed while reading: the store's damaged files, in a sentence that names
/// them and says how to repair them (`None` when every file checks out, or the check itself
/// cannot run). Footers, sizes and row counts of every table, and, when they are sound and the
/// tables hold at most [`DIAGNOSE_HASH_LIMIT`] bytes, checksums.
pub async fn damaged_files_note(store: &impl StoreTables) -> Option<String> {
    let remote = store.as_remote().ok()?;
    let name = store.display_name();
    let mut report = verify(&remote, &name, Level::Footers, 8).await.ok()?;
    if report.is_sound() && report.bytes <= DIAGNOSE_HASH_LIMIT {
        report = verify(&remote, &name, Level::Checksums, 8).await.ok()?;
    }
    if report.is_sound() {
        return None;
    }
    let mut lines = report.problem_lines();
    let n = lines.len();
    lines.truncate(5);
    let more = if n > 5 {
        format!(" and {} more", n - 5)
    } else {
        String::new()
    };
    Some(format!(
        "the store holds damaged files: {}{more}; `mcrl verify --store {name}` lists them all, \
         and with --repair re-ingests or quarantines their logs",
        lines.join("; ")
    ))
}

/// A query error, naming the damaged files of `store` when it failed while reading.
pub async fn explain(store: &impl StoreTables, e: DataFusionError) -> SqlError {
    if !is_read_error(&e) {
        return SqlError::DataFusion(e);
    }
    match damaged_files_note(store).await {
        Some(note) => SqlError::Damaged { error: e, note },
        None => SqlError::DataFusion(e),
    }
}

/// `(table, file schema, partition keys)` of every table.
pub fn table_definitions() -> Vec<(&'static str, SchemaRef, Vec<&'static str>)> {
    vec![
        (LOGS, logs_schema(), vec![]),
        (FRAMES, frames_schema(), vec![PART_LOG]),
        (TRIPLETS, triplets_schema(), vec![PART_SPLIT, PART_LOG]),
        (EMBEDDINGS, embeddings_schema(), vec![PART_MODEL, PART_LOG]),
    ]
}

/// Registers one table as a Hive-partitioned Parquet listing table at `url` (a local folder or
/// an object-store URL whose store is registered in the session).
fn register_table(
    ctx: &SessionContext,
    name: &str,
    schema: SchemaRef,
    partitions: &[&str],
    url: ListingTableUrl,
) -> Result<(), SqlError> {
    let options = ListingOptions::new(Arc::new(ParquetFormat::default()))
        .with_file_extension(".parquet")
        .with_table_partition_cols(
            partitions
                .iter()
                .map(|p| (p.to_string(), DataType::Utf8))
                .collect(),
        );
    let config = ListingTableConfig::new(url)
        .with_listing_options(options)
        .with_schema(schema);
    let table = ListingTable::try_new(config)?;
    ctx.register_table(name, Arc::new(table))?;
    Ok(())
}

/// Registers every table under `root`, a URL (`s3://bucket/prefix`, whose object store the
/// session must know) or an absolute local folder. Returns the table names.
fn register_tables_at(ctx: &SessionContext, root: &str) -> Result<Vec<String>, SqlError> {
    let root = root.trim_end_matches('/');
    let mut names = Vec::new();
    for (name, schema, partitions) in table_definitions() {
        let url = ListingTableUrl::parse(format!("{root}/{name}/"))?;
        register_table(ctx, name, schema, &partitions, url)?;
        names.push(name.to_string());
    }
    Ok(names)
}

/// A store whose tables a DataFusion session can read: a local folder ([`Store`]) or a bucket
/// ([`Remote`], read in place, nothing downloaded).
pub trait StoreTables {
    /// Registers the store's tables in `ctx` with the contract schemas (see
    /// [`register_store_tables`]). A missing table folder reads as an empty table; nothing is
    /// created or read. Returns the table names.
    fn register_tables(&self, ctx: &SessionContext) -> Result<Vec<String>, SqlError>;

    /// The store as object storage, for the file check after a failed query.
    fn as_remote(&self) -> Result<Remote, StoreError>;

    /// How error messages name the store (what `--store` would be).
    fn display_name(&self) -> String;
}

impl StoreTables for Store {
    fn register_tables(&self, ctx: &SessionContext) -> Result<Vec<String>, SqlError> {
        let root = std::path::absolute(self.root())
            .map_err(StoreError::io("cannot resolve", self.root()))?;
        let root = root.to_str().ok_or_else(|| {
            StoreError::Invalid(format!("store {} is not a UTF-8 path", root.display()))
        })?;
        register_tables_at(ctx, root)
    }

    fn as_remote(&self) -> Result<Remote, StoreError> {
        Remote::local(self.root())
    }

    fn display_name(&self) -> String {
        self.root().display().to_string()
    }
}

impl StoreTables for Remote {
    /// Registers the bucket's object store too, under the bucket's URL.
    fn register_tables(&self, ctx: &SessionContext) -> Result<Vec<String>, SqlError> {
        ctx.register_object_store(self.base_url(), self.object_store().clone());
        register_tables_at(ctx, &self.url())
    }

    fn as_remote(&self) -> Result<Remote, StoreError> {
        Ok(self.clone())
    }

    fn display_name(&self) -> String {
        self.url()
    }
}

/// Registers the tables of the store named by `store` (a `--store` argument: a local folder, a
/// `file://` URL or `s3://bucket/prefix`, the bucket reached with the `AWS_*` variables) in
/// `ctx`, with the contract schemas; nothing is created or read. Returns the table names.
pub fn register_store_tables(ctx: &SessionContext, store: &str) -> Result<Vec<String>, SqlError> {
    match StoreUrl::parse(store)? {
        StoreUrl::Local(path) => Store::at(path).register_tables(ctx),
        remote => Remote::from_url(&remote)?.register_tables(ctx),
    }
}

/// A session for store queries (information schema on, for `SHOW TABLES`).
pub fn session_config() -> SessionConfig {
    SessionConfig::new().with_information_schema(true)
}

/// A DataFusion session with the tables of `store` registered.
pub fn session(store: &impl StoreTables) -> Result<SessionContext, SqlError> {
    let ctx = SessionContext::new_with_config(session_config());
    store.register_tables(&ctx)?;
    Ok(ctx)
}

/// Runs one query on `store` and collects its result. A query that fails while reading names
/// the store's damaged files (see [`explain`]).
pub async fn query(
    store: &impl StoreTables,
    sql: &str,
) -> Result<(SchemaRef, Vec<RecordBatch>), SqlError> {
    match collect(&session(store)?, sql).await {
        Ok(r) => Ok(r),
        Err(e) => Err(explain(store, e).await),
    }
}

/// Runs one query on the store named by `store` (see [`register_store_tables`]).
pub async fn query_store(
    store: &str,
    sql: &str,
) -> Result<(SchemaRef, Vec<RecordBatch>), SqlError> {
    match StoreUrl::parse(store)? {
        StoreUrl::Local(path) => query(&Store::at(path), sql).await,
        remote => query(&Remote::from_url(&remote)?, sql).await,
    }
}

async fn collect(
    ctx: &SessionContext,
    sql: &str,
) -> Result<(SchemaRef, Vec<RecordBatch>), DataFusionError> {
    let df = ctx.sql(sql).await?;
    let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
    Ok((schema, df.collect().await?))
}

#[cfg(test)]
mod tests;
