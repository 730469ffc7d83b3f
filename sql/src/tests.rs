//! The registration's tests: an empty store, catalog rows of two generations, and a bucket
//! read in place (object_store's `InMemory`; the end-to-end test runs against a real
//! S3-compatible server).

use std::sync::Arc;

use mcrl_store::write_file;
use mcrl_store::{CatalogEntry, TableKind};
use object_store::memory::InMemory;
use url::Url;

use super::*;

/// The result of one query, pretty-printed, for tests that look for a row.
async fn query_text(store: &impl StoreTables, sql: &str) -> String {
    let (_, batches) = query(store, sql).await.unwrap();
    arrow::util::pretty::pretty_format_batches(&batches)
        .unwrap()
        .to_string()
}

fn entry(log_id: &str, n_triplets: i64) -> CatalogEntry {
    CatalogEntry {
        log_id: log_id.into(),
        source_path: "x".into(),
        content_hash: "h".into(),
        size_bytes: 1,
        source_mtime_ns: Some(1_700_000_000_000_000_000),
        format: "bag".into(),
        message_encoding: "ros1".into(),
        split: "test".into(),
        t0_ns: 0,
        t1_ns: 0,
        duration_s: 0.0,
        n_frames: 0,
        n_valid_frames: 0,
        n_triplets,
        dropped_invalid_windows: 0,
        dropped_no_image_windows: 0,
        camera_topic: "/c".into(),
        topics: vec![],
        sync_params: "{}".into(),
        ingested_at_ns: 0,
        mcrl_version: "t".into(),
        files: None,
        absent_channels: Vec::new(),
    }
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
    entry("a", 7).write(&store.catalog_file("a")).unwrap();
    entry("b", 3).write(&store.catalog_file("b")).unwrap();
    let text = query_text(&store, "SELECT sum(n_triplets) AS n FROM logs").await;
    assert!(text.contains("10"), "{text}");
}

#[tokio::test]
async fn catalog_rows_from_before_the_mtime_and_files_columns_read_beside_new_ones() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let batch = entry("old_log", 1).to_batch().unwrap();
    // The oldest rows have neither the mtime nor the files column.
    let keep: Vec<usize> = (0..batch.num_columns())
        .filter(|&i| {
            !["source_mtime_ns", "files"].contains(&batch.schema().field(i).name().as_str())
        })
        .collect();
    let old = batch.project(&keep).unwrap();
    write_file(
        &store.catalog_file("old_log"),
        old.schema(),
        TableKind::Logs,
        &[],
        &[old],
    )
    .unwrap();
    let new = CatalogEntry {
        files: Some(vec![mcrl_store::FileRecord {
            path: "frames/log=new_log/part-0.parquet".into(),
            size: 1,
            blake3: "00".into(),
            rows: 0,
        }]),
        ..entry("new_log", 1)
    };
    new.write(&store.catalog_file("new_log")).unwrap();
    let text = query_text(
        &store,
        "SELECT count(*) AS n, count(source_mtime_ns) AS with_mtime, count(files) AS with_files FROM logs",
    )
    .await;
    assert!(text.contains("| 2 | 1          | 1          |"), "{text}");
}

#[tokio::test]
async fn sql_runs_on_the_bucket_in_place() {
    let dir = tempfile::tempdir().unwrap();
    let local = Store::open(dir.path()).unwrap();
    let remote = Remote::with_store(
        Arc::new(InMemory::new()),
        Url::parse("memory://test").unwrap(),
        "fleet/store",
    );
    for id in ["a", "b"] {
        entry(id, 2).write(&local.catalog_file(id)).unwrap();
        remote.push_log(&local, id).await.unwrap();
    }
    // Nothing local is read: the rows come from the bucket.
    std::fs::remove_dir_all(dir.path().join("logs")).unwrap();
    let text = query_text(
        &remote,
        "SELECT count(*) AS n, min(log_id) AS first FROM logs",
    )
    .await;
    assert!(text.contains("| 2 | a     |"), "{text}");
    let (_, batches) = query(&remote, "SELECT count(*) FROM triplets")
        .await
        .unwrap();
    assert_eq!(batches[0].num_rows(), 1);
}

#[test]
fn a_query_that_does_not_plan_names_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let err = runtime
        .block_on(query(&Store::at(dir.path()), "SELECT nope FROM frames"))
        .unwrap_err();
    assert!(matches!(err, SqlError::DataFusion(_)), "{err:?}");
    assert!(err.to_string().starts_with("SQL error: "), "{err}");
    assert!(err.to_string().contains("nope"), "{err}");
}

#[tokio::test]
async fn a_query_that_fails_on_a_damaged_file_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    entry("a", 1).write(&store.catalog_file("a")).unwrap();
    entry("b", 1).write(&store.catalog_file("b")).unwrap();
    let file = store.catalog_file("b");
    let len = std::fs::metadata(&file).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&file)
        .unwrap()
        .set_len(len - 10)
        .unwrap();
    let err = query(&store, "SELECT count(*) FROM logs")
        .await
        .unwrap_err();
    assert!(matches!(err, SqlError::Damaged { .. }), "{err:?}");
    let text = err.to_string();
    assert!(text.contains("logs/part-b.parquet"), "{text}");
    assert!(text.contains("mcrl verify --store"), "{text}");
    // A query that does not read the damaged file still answers; one that is wrong by its
    // own text is not blamed on the store.
    assert!(query(&store, "SELECT count(*) FROM frames").await.is_ok());
    let err = query(&store, "SELECT nope FROM logs").await.unwrap_err();
    assert!(matches!(err, SqlError::DataFusion(_)), "{err:?}");

    // The same on a bucket read in place.
    let remote = Remote::with_store(
        Arc::new(InMemory::new()),
        Url::parse("memory://test").unwrap(),
        "s",
    );
    let local = tempfile::tempdir().unwrap();
    let local = Store::open(local.path()).unwrap();
    entry("c", 1).write(&local.catalog_file("c")).unwrap();
    remote.push_log(&local, "c").await.unwrap();
    use object_store::ObjectStoreExt;
    remote
        .object_store()
        .put(
            &remote.key("logs/part-c.parquet"),
            object_store::PutPayload::from(b"PAR1 not a footer".to_vec()),
        )
        .await
        .unwrap();
    let err = query(&remote, "SELECT count(*) FROM logs")
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("logs/part-c.parquet"), "{err}");
}
