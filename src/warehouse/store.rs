//! Warehouses on an object store (`s3://bucket/prefix`): the tables' Parquet files and Delta logs
//! live in the bucket, written and read through `object_store` (the crate deltalake itself
//! reads with), so that the workers of a sharded ingest (`--shard I/N`) on many machines commit
//! into one warehouse. Delta's commit protocol needs a put that fails when the object exists;
//! S3 gives it with `If-None-Match` (object_store's default for S3), so no lock table is needed.
//!
//! Credentials, region and endpoint come from the standard `AWS_*` environment variables
//! (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT_URL`, and
//! `AWS_ALLOW_HTTP=true` for a local S3-compatible server). GCS and Azure URLs are recognised
//! and refused with the reason: their object_store back-ends are not compiled in.

use super::{Result, WarehouseError};
use deltalake::DeltaResult;
use deltalake::logstore::{
    LogStore, LogStoreFactory, ObjectStoreFactory, ObjectStoreRef, StorageConfig, default_logstore,
    logstore_factories, object_store_factories,
};
use object_store::ObjectStore;
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as StorePath;
use std::path::Path;
use std::sync::{Arc, Once};
use url::Url;

/// Where a warehouse lives when `--warehouse` names a URL rather than a folder.
pub(crate) struct Remote {
    /// The warehouse root, ending in `/`.
    pub url: Url,
    pub store: Arc<dyn ObjectStore>,
    /// The root's path inside the bucket.
    pub prefix: StorePath,
}

/// The URL a `--warehouse` value names, or None for a local folder.
pub(crate) fn remote_url(root: &Path) -> Result<Option<Url>> {
    let Some(s) = root.to_str() else {
        return Ok(None);
    };
    let Some((scheme, _)) = s.split_once("://") else {
        return Ok(None);
    };
    let bad = |msg: String| WarehouseError::Location {
        location: s.to_string(),
        msg,
    };
    match scheme {
        "s3" | "s3a" => {}
        "gs" | "az" | "abfs" | "abfss" | "adl" => {
            return Err(bad(format!(
                "{scheme}:// warehouses need object_store's gcp/azure back-ends, which this build does not include; use s3:// (any S3-compatible store) or a local folder"
            )));
        }
        _ => {
            return Err(bad(format!(
                "unknown scheme {scheme}://; a warehouse is a local folder or s3://bucket/prefix"
            )));
        }
    }
    let mut url = Url::parse(s).map_err(|e| bad(e.to_string()))?;
    if url.host_str().is_none_or(str::is_empty) {
        return Err(bad("no bucket: expected s3://bucket/prefix".into()));
    }
    if !url.path().ends_with('/') {
        url.set_path(&format!("{}/", url.path()));
    }
    Ok(Some(url))
}

fn s3_store(url: &Url) -> object_store::Result<Arc<dyn ObjectStore>> {
    Ok(Arc::new(
        AmazonS3Builder::from_env().with_url(url.as_str()).build()?,
    ))
}

impl Remote {
    pub fn open(url: Url) -> Result<Remote> {
        register();
        let err = |e: object_store::Error| WarehouseError::Location {
            location: url.to_string(),
            msg: format!("{e} (credentials and endpoint come from AWS_* environment variables)"),
        };
        let store = s3_store(&url).map_err(err)?;
        let prefix = StorePath::from_url_path(url.path()).map_err(|e| err(e.into()))?;
        Ok(Remote { url, store, prefix })
    }

    /// The URL of a table's root.
    pub fn table_url(&self, table: &str) -> Url {
        let mut u = self.url.clone();
        u.set_path(&format!("{}{table}/", self.url.path()));
        u
    }

    /// The object path of `rel` (`/`-separated) under a table.
    pub fn path(&self, table: &str, rel: &str) -> StorePath {
        let mut p = self.prefix.clone().join(table);
        for part in rel.split('/').filter(|s| !s.is_empty()) {
            p = p.join(part);
        }
        p
    }
}

/// Teaches deltalake to open `s3://` tables with our S3 store and its default log store (whose
/// commits are conditional puts), once per process.
fn register() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        for scheme in ["s3://", "s3a://"] {
            if let Ok(u) = Url::parse(scheme) {
                object_store_factories().insert(u.clone(), Arc::new(S3Stores));
                logstore_factories().insert(u, Arc::new(PlainLogs));
            }
        }
    });
}

struct S3Stores;

impl ObjectStoreFactory for S3Stores {
    fn parse_url_opts(
        &self,
        url: &Url,
        _config: &StorageConfig,
    ) -> DeltaResult<(ObjectStoreRef, StorePath)> {
        let store = s3_store(url)?;
        let path = StorePath::from_url_path(url.path()).map_err(object_store::Error::from)?;
        Ok((store, path))
    }
}

struct PlainLogs;

impl LogStoreFactory for PlainLogs {
    fn with_options(
        &self,
        prefixed_store: ObjectStoreRef,
        root_store: ObjectStoreRef,
        location: &Url,
        options: &StorageConfig,
    ) -> DeltaResult<Arc<dyn LogStore>> {
        Ok(default_logstore(
            prefixed_store,
            root_store,
            location,
            options,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warehouse_locations_are_folders_or_s3_urls() {
        assert!(
            remote_url(Path::new("warehouse"))
                .expect("folder")
                .is_none()
        );
        assert!(remote_url(Path::new("/tmp/wh")).expect("folder").is_none());
        let u = remote_url(Path::new("s3://bucket/a/wh"))
            .expect("s3")
            .expect("url");
        assert_eq!(u.as_str(), "s3://bucket/a/wh/");
        let r = Remote {
            url: u.clone(),
            store: Arc::new(object_store::memory::InMemory::new()),
            prefix: StorePath::from_url_path(u.path()).expect("path"),
        };
        assert_eq!(
            r.table_url("sessions").as_str(),
            "s3://bucket/a/wh/sessions/"
        );
        assert_eq!(
            r.path("lidar_points", "data/abc/a0/part-00000.parquet")
                .as_ref(),
            "a/wh/lidar_points/data/abc/a0/part-00000.parquet"
        );
        for bad in ["gs://b/wh", "ftp://b/wh", "s3:///wh"] {
            let e = remote_url(Path::new(bad)).expect_err(bad).to_string();
            assert!(e.contains(bad.trim_end_matches('/')), "{e}");
        }
    }
}
