//! An object-store registry for DataFusion that reaches any `s3://bucket` with the usual `AWS_*`
//! variables (and local files as `file://`), creating each bucket's client on first use. The
//! Ballista scheduler and executors run with it, so a query planned on an `s3://` store is
//! listed and read by every process from the same bucket, configured the same way.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use datafusion::error::DataFusionError;
use datafusion::execution::object_store::ObjectStoreRegistry;
use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::ObjectStore;
use url::Url;

/// Object stores by `scheme://host`, S3 buckets built from the environment on demand.
#[derive(Debug, Default)]
pub struct EnvObjectStores {
    stores: Mutex<HashMap<String, Arc<dyn ObjectStore>>>,
}

fn key(url: &Url) -> String {
    format!("{}://{}", url.scheme(), url.host_str().unwrap_or(""))
}

impl ObjectStoreRegistry for EnvObjectStores {
    fn register_store(
        &self,
        url: &Url,
        store: Arc<dyn ObjectStore>,
    ) -> Option<Arc<dyn ObjectStore>> {
        let mut stores = self.stores.lock().unwrap_or_else(|p| p.into_inner());
        stores.insert(key(url), store)
    }

    fn deregister_store(&self, url: &Url) -> datafusion::error::Result<Arc<dyn ObjectStore>> {
        let mut stores = self.stores.lock().unwrap_or_else(|p| p.into_inner());
        stores.remove(&key(url)).ok_or_else(|| {
            DataFusionError::Execution(format!("no object store is registered for {url}"))
        })
    }

    fn get_store(&self, url: &Url) -> datafusion::error::Result<Arc<dyn ObjectStore>> {
        let k = key(url);
        let mut stores = self.stores.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = stores.get(&k) {
            return Ok(Arc::clone(s));
        }
        let store: Arc<dyn ObjectStore> = match url.scheme() {
            "file" => Arc::new(LocalFileSystem::new()),
            "s3" => {
                let bucket = url.host_str().unwrap_or("");
                Arc::new(
                    AmazonS3Builder::from_env()
                        .with_bucket_name(bucket)
                        .build()
                        .map_err(|e| {
                            DataFusionError::Execution(format!(
                                "cannot set up the S3 client for s3://{bucket} from the AWS_* \
                                 variables: {e}"
                            ))
                        })?,
                )
            }
            other => {
                return Err(DataFusionError::Execution(format!(
                    "{url}: the {other}:// scheme is not supported; the store is a local \
                     folder or s3://bucket/prefix"
                )))
            }
        };
        stores.insert(k, Arc::clone(&store));
        Ok(store)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_and_buckets_resolve_and_other_schemes_are_named() {
        let reg = EnvObjectStores::default();
        assert!(reg.get_store(&Url::parse("file:///tmp/x").unwrap()).is_ok());
        let s3 = Url::parse("s3://some-bucket/a/b").unwrap();
        let first = reg.get_store(&s3).unwrap();
        let again = reg
            .get_store(&Url::parse("s3://some-bucket/c").unwrap())
            .unwrap();
        assert!(Arc::ptr_eq(&first, &again), "one client per bucket");
        let err = reg
            .get_store(&Url::parse("gs://b/x").unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("gs://"), "{err}");
    }
}
