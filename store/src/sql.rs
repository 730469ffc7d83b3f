//! SQL over the store with DataFusion: `logs`, `frames`, `triplets` and `embeddings` are
//! registered as Hive-partitioned listing tables with the contract's schemas, so a query works
//! on an empty store and partition keys (`split`, `log`, `model`) are ordinary columns.
//!
//! [`register_store_tables`] is the one registration: `mcrl sql` (in process and on a
//! Ballista cluster), the server's `/v1/sql` and anything else that queries the store call it,
//! so every entry point sees the same tables with the same schemas, whether the store is a
//! local folder or an `s3://` prefix.

use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, SchemaRef};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{
    ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl,
};
use datafusion::prelude::{SessionConfig, SessionContext};
use mcrl_schemas::tables::{
    embeddings_schema, frames_schema, logs_schema, triplets_schema, EMBEDDINGS, FRAMES, LOGS,
    PART_LOG, PART_MODEL, PART_SPLIT, TRIPLETS,
};

use crate::error::StoreError;
use crate::layout::Store;
use crate::remote::Remote;
use crate::url::StoreUrl;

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
pub(crate) fn register_table(
    ctx: &SessionContext,
    name: &str,
    schema: SchemaRef,
    partitions: &[&str],
    url: ListingTableUrl,
) -> Result<(), StoreError> {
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
pub(crate) fn register_tables_at(
    ctx: &SessionContext,
    root: &str,
) -> Result<Vec<String>, StoreError> {
    let root = root.trim_end_matches('/');
    let mut names = Vec::new();
    for (name, schema, partitions) in table_definitions() {
        let url = ListingTableUrl::parse(format!("{root}/{name}/"))?;
        register_table(ctx, name, schema, &partitions, url)?;
        names.push(name.to_string());
    }
    Ok(names)
}

/// Registers the tables of the store named by `store` (a `--store` argument: a local folder, a
/// `file://` URL or `s3://bucket/prefix`, the bucket reached with the `AWS_*` variables) in
/// `ctx`, with the contract schemas; nothing is created or read. Returns the table names.
pub fn register_store_tables(ctx: &SessionContext, store: &str) -> Result<Vec<String>, StoreError> {
    match StoreUrl::parse(store)? {
        StoreUrl::Local(path) => Store::at(path).register_tables(ctx),
        remote => Remote::from_url(&remote)?.register_tables(ctx),
    }
}

/// Runs one query on the store named by `store` (see [`register_store_tables`]).
pub async fn query_store(
    store: &str,
    sql: &str,
) -> Result<(SchemaRef, Vec<RecordBatch>), StoreError> {
    let ctx = SessionContext::new_with_config(session_config());
    register_store_tables(&ctx, store)?;
    let df = ctx.sql(sql).await?;
    let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
    Ok((schema, df.collect().await?))
}

/// A session for store queries (information schema on, for `SHOW TABLES`).
pub fn session_config() -> SessionConfig {
    SessionConfig::new().with_information_schema(true)
}

impl Store {
    /// A DataFusion session with the store's tables registered.
    pub fn session(&self) -> Result<SessionContext, StoreError> {
        let ctx = SessionContext::new_with_config(session_config());
        self.register_tables(&ctx)?;
        Ok(ctx)
    }

    /// Registers the store's tables in an existing session (see [`register_store_tables`]). A
    /// missing table folder reads as an empty table; nothing is created.
    pub fn register_tables(&self, ctx: &SessionContext) -> Result<Vec<String>, StoreError> {
        let root = std::path::absolute(self.root())
            .map_err(StoreError::io("cannot resolve", self.root()))?;
        let root = root.to_str().ok_or_else(|| {
            StoreError::Invalid(format!("store {} is not a UTF-8 path", root.display()))
        })?;
        register_tables_at(ctx, root)
    }

    /// Runs one query and collects its result.
    pub async fn query(&self, sql: &str) -> Result<(SchemaRef, Vec<RecordBatch>), StoreError> {
        let ctx = self.session()?;
        let df = ctx.sql(sql).await?;
        let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
        let batches = df.collect().await?;
        Ok((schema, batches))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::catalog::CatalogEntry;

    /// The result of one query, pretty-printed, for tests that look for a row.
    pub(crate) async fn query_text(store: &Store, sql: &str) -> String {
        let (_, batches) = store.query(sql).await.unwrap();
        arrow::util::pretty::pretty_format_batches(&batches)
            .unwrap()
            .to_string()
    }

    #[tokio::test]
    async fn empty_store_answers_and_catalog_is_queryable() {
        // Not even the table folders exist: every table reads as empty.
        let dir = tempfile::tempdir().unwrap();
        for table in ["triplets", "frames", "embeddings", "logs"] {
            let text = query_text(
                &Store::at(dir.path()),
                &format!("SELECT count(*) AS n FROM {table}"),
            )
            .await;
            assert!(text.contains("| 0 |"), "{table}: {text}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let store = Store::open(dir.path()).unwrap();
        let ctx = SessionContext::new();
        let names = register_store_tables(&ctx, dir.path().to_str().unwrap()).unwrap();
        assert_eq!(names, vec!["logs", "frames", "triplets", "embeddings"]);
        let cols = ctx.table("embeddings").await.unwrap().schema().clone();
        assert!(cols.field_with_unqualified_name("model").is_ok());
        assert!(cols.field_with_unqualified_name("log").is_ok());
        let mut entry = CatalogEntry {
            log_id: "a".into(),
            source_path: "x".into(),
            content_hash: "h".into(),
            size_bytes: 1,
            source_mtime_ns: None,
            format: "bag".into(),
            message_encoding: "ros1".into(),
            split: "test".into(),
            t0_ns: 0,
            t1_ns: 0,
            duration_s: 0.0,
            n_frames: 0,
            n_valid_frames: 0,
            n_triplets: 7,
            dropped_invalid_windows: 0,
            dropped_no_image_windows: 0,
            camera_topic: "/c".into(),
            topics: vec![],
            sync_params: "{}".into(),
            ingested_at_ns: 0,
            mcrl_version: "t".into(),
        };
        entry.write(&store.catalog_file("a")).unwrap();
        entry.log_id = "b".into();
        entry.n_triplets = 3;
        entry.write(&store.catalog_file("b")).unwrap();
        let text = query_text(&store, "SELECT sum(n_triplets) AS n FROM logs").await;
        assert!(text.contains("10"), "{text}");
    }
}
