//! What `--store` names: a local folder (a plain path or a `file://` URL) or an S3 bucket and
//! prefix (`s3://bucket/prefix`). Parsing is strict so that a typo never silently becomes a
//! local folder called `s3:`.

use std::fmt;
use std::path::{Path, PathBuf};

use crate::error::StoreError;

/// A parsed `--store` argument.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StoreUrl {
    /// A folder on this machine.
    Local(PathBuf),
    /// `s3://bucket/prefix` (the prefix may be empty; it never starts or ends with `/`).
    S3 { bucket: String, prefix: String },
}

impl StoreUrl {
    /// Parses `s3://bucket/prefix`, `file:///path` or a plain path.
    pub fn parse(s: &str) -> Result<StoreUrl, StoreError> {
        let trimmed = s.trim();
        if trimmed.is_empty() {
            return Err(StoreError::Invalid(
                "the store is empty; give a folder, file:// URL or s3://bucket/prefix".into(),
            ));
        }
        if let Some(rest) = trimmed.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            let valid_bucket = (3..=63).contains(&bucket.len())
                && bucket
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '.');
            if !valid_bucket {
                return Err(StoreError::Invalid(format!(
                    "store {s}: {bucket:?} is not an S3 bucket name (3 to 63 lower-case letters, \
                     digits, '-' or '.')"
                )));
            }
            let prefix = prefix.trim_matches('/');
            if prefix.split('/').any(|p| p == "." || p == "..") || prefix.contains("//") {
                return Err(StoreError::Invalid(format!(
                    "store {s}: the prefix {prefix:?} holds an empty, '.' or '..' segment"
                )));
            }
            return Ok(StoreUrl::S3 {
                bucket: bucket.to_string(),
                prefix: prefix.to_string(),
            });
        }
        if let Some(path) = trimmed.strip_prefix("file://") {
            if path.is_empty() {
                return Err(StoreError::Invalid(format!(
                    "store {s}: the file:// URL has no path"
                )));
            }
            return Ok(StoreUrl::Local(PathBuf::from(path)));
        }
        if let Some((scheme, _)) = trimmed.split_once("://") {
            return Err(StoreError::Invalid(format!(
                "store {s}: the {scheme}:// scheme is not supported; use a local folder, a \
                 file:// URL or s3://bucket/prefix (S3-compatible servers through AWS_ENDPOINT_URL)"
            )));
        }
        Ok(StoreUrl::Local(PathBuf::from(s)))
    }

    pub fn is_remote(&self) -> bool {
        !matches!(self, StoreUrl::Local(_))
    }

    /// The local folder, if this is one.
    pub fn local_path(&self) -> Option<&Path> {
        match self {
            StoreUrl::Local(p) => Some(p),
            StoreUrl::S3 { .. } => None,
        }
    }
}

impl fmt::Display for StoreUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StoreUrl::Local(p) => write!(f, "{}", p.display()),
            StoreUrl::S3 { bucket, prefix } if prefix.is_empty() => write!(f, "s3://{bucket}"),
            StoreUrl::S3 { bucket, prefix } => write!(f, "s3://{bucket}/{prefix}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_local_file_and_s3_stores() {
        assert_eq!(
            StoreUrl::parse("store/").unwrap(),
            StoreUrl::Local(PathBuf::from("store/"))
        );
        assert_eq!(
            StoreUrl::parse("file:///data/store").unwrap(),
            StoreUrl::Local(PathBuf::from("/data/store"))
        );
        let s3 = StoreUrl::parse("s3://fleet-logs/runs/2026/").unwrap();
        assert_eq!(
            s3,
            StoreUrl::S3 {
                bucket: "fleet-logs".into(),
                prefix: "runs/2026".into()
            }
        );
        assert_eq!(s3.to_string(), "s3://fleet-logs/runs/2026");
        assert!(s3.is_remote());
        assert_eq!(
            StoreUrl::parse("s3://bucket").unwrap().to_string(),
            "s3://bucket"
        );
        for bad in [
            "",
            "s3://",
            "s3://Bad_Bucket/x",
            "s3://b/x",
            "s3://bucket/a/../b",
            "gs://b/x",
        ] {
            let err = StoreUrl::parse(bad).unwrap_err().to_string();
            assert!(!err.is_empty(), "{bad}");
        }
        assert!(StoreUrl::parse("gs://bucket/x")
            .unwrap_err()
            .to_string()
            .contains("gs:// scheme is not supported"));
    }
}
