//! Tests of the remote store on object_store's `InMemory`, wrapped so that the order of every
//! write and delete is recorded (the end-to-end test runs the same code against a real
//! S3-compatible server).

use std::fmt;
use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use futures::stream::BoxStream;
use object_store::memory::InMemory;
use object_store::{
    CopyOptions, GetOptions, GetResult, ListResult, MultipartUpload, PutMultipartOptions,
    PutOptions, PutResult,
};

use super::*;
use crate::catalog::tests::sample_entry;

/// `InMemory` that records `put <key>`, `copy <key>` and `delete <key>` in order.
#[derive(Debug, Default)]
struct Recording {
    inner: InMemory,
    ops: Arc<Mutex<Vec<String>>>,
}

impl Recording {
    fn log(&self, op: &str, key: &ObjectPath) {
        if let Ok(mut ops) = self.ops.lock() {
            ops.push(format!("{op} {key}"));
        }
    }
}

impl fmt::Display for Recording {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Recording({})", self.inner)
    }
}

#[async_trait]
impl ObjectStore for Recording {
    async fn put_opts(
        &self,
        location: &ObjectPath,
        payload: PutPayload,
        opts: PutOptions,
    ) -> object_store::Result<PutResult> {
        self.log("put", location);
        self.inner.put_opts(location, payload, opts).await
    }

    async fn put_multipart_opts(
        &self,
        location: &ObjectPath,
        opts: PutMultipartOptions,
    ) -> object_store::Result<Box<dyn MultipartUpload>> {
        self.log("put", location);
        self.inner.put_multipart_opts(location, opts).await
    }

    async fn get_opts(
        &self,
        location: &ObjectPath,
        options: GetOptions,
    ) -> object_store::Result<GetResult> {
        self.inner.get_opts(location, options).await
    }

    fn delete_stream(
        &self,
        locations: BoxStream<'static, object_store::Result<ObjectPath>>,
    ) -> BoxStream<'static, object_store::Result<ObjectPath>> {
        let ops = self.ops.clone();
        let logged = locations
            .map(move |p| {
                if let (Ok(p), Ok(mut ops)) = (&p, ops.lock()) {
                    ops.push(format!("delete {p}"));
                }
                p
            })
            .boxed();
        self.inner.delete_stream(logged)
    }

    fn list(
        &self,
        prefix: Option<&ObjectPath>,
    ) -> BoxStream<'static, object_store::Result<ObjectMeta>> {
        self.inner.list(prefix)
    }

    async fn list_with_delimiter(
        &self,
        prefix: Option<&ObjectPath>,
    ) -> object_store::Result<ListResult> {
        self.inner.list_with_delimiter(prefix).await
    }

    async fn copy_opts(
        &self,
        from: &ObjectPath,
        to: &ObjectPath,
        options: CopyOptions,
    ) -> object_store::Result<()> {
        self.log("copy", to);
        self.inner.copy_opts(from, to, options).await
    }
}

fn remote() -> (Remote, Arc<Mutex<Vec<String>>>) {
    let store = Recording::default();
    let ops = store.ops.clone();
    let base = Url::parse("memory://test").unwrap();
    (
        Remote::with_store(Arc::new(store), base, "fleet/store"),
        ops,
    )
}

/// Publishes a fake log in a local store: one frames file, one triplets file, its catalog row.
fn local_log(store: &Store, log_id: &str, split: &str, marker: &str) {
    let frames = store.frames_dir(log_id);
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::write(frames.join("part-0.parquet"), format!("frames {marker}")).unwrap();
    let triplets = store.triplets_dir(split, log_id);
    std::fs::create_dir_all(&triplets).unwrap();
    std::fs::write(
        triplets.join("part-0.parquet"),
        format!("triplets {marker}"),
    )
    .unwrap();
    let mut entry = sample_entry(log_id);
    entry.split = split.into();
    entry.write(&store.catalog_file(log_id)).unwrap();
}

async fn keys(remote: &Remote) -> Vec<String> {
    remote.list("").await.unwrap().into_keys().collect()
}

#[tokio::test]
async fn push_log_stages_then_publishes_the_catalog_row_last() {
    let dir = tempfile::tempdir().unwrap();
    let local = Store::open(dir.path()).unwrap();
    local_log(&local, "log_a", "train", "one");
    let (remote, ops) = remote();

    let report = remote.push_log(&local, "log_a").await.unwrap();
    assert_eq!(report.files, 3);
    assert_eq!(
        keys(&remote).await,
        vec![
            "frames/log=log_a/part-0.parquet",
            "logs/part-log_a.parquet",
            "triplets/split=train/log=log_a/part-0.parquet",
        ]
    );
    let ops = ops.lock().unwrap().clone();
    assert_eq!(
        ops.last().map(String::as_str),
        Some("put fleet/store/logs/part-log_a.parquet"),
        "{ops:#?}"
    );
    // Data reaches its final keys only by copy from the staging prefix, and only after every
    // staged upload.
    let first_copy = ops.iter().position(|o| o.starts_with("copy")).unwrap();
    assert!(ops[..first_copy]
        .iter()
        .all(|o| o.contains("/_staging/") || o.starts_with("delete")));
    assert!(ops
        .iter()
        .filter(|o| o.starts_with("put"))
        .take(2)
        .all(|o| o.contains("fleet/store/_staging/")));
}

#[tokio::test]
async fn a_repush_replaces_old_keys_and_moves_splits() {
    let dir = tempfile::tempdir().unwrap();
    let local = Store::open(dir.path()).unwrap();
    let (remote, ops) = remote();
    local_log(&local, "log_a", "train", "one");
    remote.push_log(&local, "log_a").await.unwrap();
    // Re-ingested into another split, with a differently named frames file.
    std::fs::remove_dir_all(local.triplets_dir("train", "log_a")).unwrap();
    std::fs::remove_dir_all(local.frames_dir("log_a")).unwrap();
    local_log(&local, "log_a", "test", "two");
    std::fs::rename(
        local.frames_dir("log_a").join("part-0.parquet"),
        local.frames_dir("log_a").join("part-1.parquet"),
    )
    .unwrap();
    ops.lock().unwrap().clear();
    let report = remote.push_log(&local, "log_a").await.unwrap();
    assert_eq!(
        report.removed, 2,
        "the old frames file and the old split's triplets"
    );
    assert_eq!(
        keys(&remote).await,
        vec![
            "frames/log=log_a/part-1.parquet",
            "logs/part-log_a.parquet",
            "triplets/split=test/log=log_a/part-0.parquet",
        ]
    );
    let ops = ops.lock().unwrap().clone();
    // The old catalog row is retired before any final key changes.
    let retire = ops
        .iter()
        .position(|o| o == "delete fleet/store/logs/part-log_a.parquet")
        .unwrap();
    let first_copy = ops.iter().position(|o| o.starts_with("copy")).unwrap();
    assert!(retire < first_copy, "{ops:#?}");
    assert_eq!(
        ops.last().map(String::as_str),
        Some("put fleet/store/logs/part-log_a.parquet")
    );
}

#[tokio::test]
async fn pull_mirrors_skips_unchanged_files_and_drops_deleted_ones() {
    let src_dir = tempfile::tempdir().unwrap();
    let src = Store::open(src_dir.path()).unwrap();
    let (remote, _) = remote();
    for id in ["a", "b"] {
        local_log(&src, id, "train", id);
        remote.push_log(&src, id).await.unwrap();
    }
    let cache_dir = tempfile::tempdir().unwrap();
    let cache = Store::open(cache_dir.path()).unwrap();
    let first = remote.pull(&cache, &ALL_TABLES).await.unwrap();
    assert_eq!(first.downloaded, 6);
    assert_eq!(cache.catalog().unwrap().len(), 2);
    assert_eq!(
        std::fs::read_to_string(cache.triplets_dir("train", "b").join("part-0.parquet")).unwrap(),
        "triplets b"
    );
    let again = remote.pull(&cache, &ALL_TABLES).await.unwrap();
    assert_eq!((again.downloaded, again.unchanged), (0, 6));

    remote
        .object_store()
        .delete(&remote.key("logs/part-a.parquet"))
        .await
        .unwrap();
    let after = remote.pull(&cache, &[LOGS]).await.unwrap();
    assert_eq!(after.removed, 1);
    let ids: Vec<String> = cache
        .catalog()
        .unwrap()
        .into_iter()
        .map(|e| e.log_id)
        .collect();
    assert_eq!(ids, vec!["b"]);
}

#[tokio::test]
async fn push_dir_replaces_a_folder_and_large_files_go_in_parts() {
    let dir = tempfile::tempdir().unwrap();
    let local = Store::open(dir.path()).unwrap();
    let (remote, _) = remote();
    let remote = remote.with_multipart_threshold(1024);
    let emb = local.embeddings_log_dir("m1", "a");
    std::fs::create_dir_all(&emb).unwrap();
    std::fs::write(emb.join("part-0.parquet"), vec![7u8; 8 * 1024 * 1024]).unwrap();
    std::fs::write(emb.join("part-1.parquet"), b"old").unwrap();
    let logs = ["a".to_string(), "b".to_string()];
    std::fs::create_dir_all(local.embeddings_log_dir("m1", "b")).unwrap();
    std::fs::write(
        local.embeddings_log_dir("m1", "b").join("part-0.parquet"),
        b"b",
    )
    .unwrap();
    remote.push_embeddings(&local, "m1", &logs).await.unwrap();
    std::fs::remove_file(emb.join("part-1.parquet")).unwrap();
    // Log b's triplets went, and its embeddings with them.
    std::fs::remove_dir_all(local.embeddings_log_dir("m1", "b")).unwrap();
    let report = remote.push_embeddings(&local, "m1", &logs).await.unwrap();
    assert_eq!(report.removed, 2);
    assert_eq!(
        keys(&remote).await,
        vec!["embeddings/model=m1/log=a/part-0.parquet"]
    );
    let got = remote
        .object_store()
        .get(&remote.key("embeddings/model=m1/log=a/part-0.parquet"))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert_eq!(got.len(), 8 * 1024 * 1024);
    let empty = tempfile::tempdir().unwrap();
    let err = remote
        .push_dir(empty.path(), "models/m2")
        .await
        .unwrap_err();
    assert!(err.to_string().contains("holds no files"), "{err}");
}

#[tokio::test]
async fn stale_staging_is_swept() {
    let dir = tempfile::tempdir().unwrap();
    let local = Store::open(dir.path()).unwrap();
    let (remote, _) = remote();
    for id in ["a", "b"] {
        local_log(&local, id, "train", id);
        remote.push_log(&local, id).await.unwrap();
    }
    remote
        .object_store()
        .put(
            &remote.key("_staging/dead/x"),
            PutPayload::from_static(b"x"),
        )
        .await
        .unwrap();
    assert_eq!(
        remote
            .clean_stale_staging(Duration::from_secs(3600))
            .await
            .unwrap(),
        0
    );
    assert_eq!(remote.clean_stale_staging(Duration::ZERO).await.unwrap(), 1);
    assert!(keys(&remote)
        .await
        .iter()
        .all(|k| !k.starts_with("_staging")));
}

#[test]
fn a_local_url_opens_the_folder_and_work_dirs_are_per_url() {
    let dir = tempfile::tempdir().unwrap();
    let (store, remote) = prepare_local(dir.path().to_str().unwrap(), None).unwrap();
    assert!(remote.is_none());
    assert_eq!(store.root(), dir.path());
    let a = default_work_dir(&StoreUrl::parse("s3://bucket/a").unwrap());
    let b = default_work_dir(&StoreUrl::parse("s3://bucket/b").unwrap());
    assert_ne!(a, b);
    assert!(a.to_string_lossy().contains("s3-bucket-"));
}
