//! SQL over the store with DataFusion: `logs`, `frames`, `triplets` and `embeddings` are
//! registered as Hive-partitioned listing tables with the contract's schemas, so a query works
//! on an empty store and partition keys (`split`, `log`, `model`) are ordinary columns.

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

/// `(table, file schema, partition keys)` of every table.
pub fn table_definitions() -> Vec<(&'static str, SchemaRef, Vec<&'static str>)> {
    vec![
        (LOGS, logs_schema(), vec![]),
        (FRAMES, frames_schema(), vec![PART_LOG]),
        (TRIPLETS, triplets_schema(), vec![PART_SPLIT, PART_LOG]),
        (EMBEDDINGS, embeddings_schema(), vec![PART_MODEL]),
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

impl Store {
    /// A DataFusion session with the store's tables registered.
    pub fn session(&self) -> Result<SessionContext, StoreError> {
        let config = SessionConfig::new().with_information_schema(true);
        let ctx = SessionContext::new_with_config(config);
        self.register_tables(&ctx)?;
        Ok(ctx)
    }

    /// Registers the store's tables in an existing session.
    pub fn register_tables(&self, ctx: &SessionContext) -> Result<(), StoreError> {
        for (name, schema, partitions) in table_definitions() {
            let dir = self.table_dir(name);
            std::fs::create_dir_all(&dir).map_err(StoreError::io("cannot create", &dir))?;
            let dir = dir
                .canonicalize()
                .map_err(StoreError::io("cannot resolve", &dir))?;
            let url = ListingTableUrl::parse(format!("{}/", dir.display()))?;
            register_table(ctx, name, schema, &partitions, url)?;
        }
        Ok(())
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
mod tests {
    use super::*;
    use crate::catalog::CatalogEntry;

    #[tokio::test]
    async fn empty_store_answers_and_catalog_is_queryable() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let (_, batches) = store
            .query("SELECT count(*) AS n FROM triplets")
            .await
            .unwrap();
        assert_eq!(batches[0].num_rows(), 1);
        let mut entry = CatalogEntry {
            log_id: "a".into(),
            source_path: "x".into(),
            content_hash: "h".into(),
            size_bytes: 1,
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
        let (_, batches) = store
            .query("SELECT sum(n_triplets) AS n FROM logs")
            .await
            .unwrap();
        let text = arrow::util::pretty::pretty_format_batches(&batches)
            .unwrap()
            .to_string();
        assert!(text.contains("10"), "{text}");
    }
}
