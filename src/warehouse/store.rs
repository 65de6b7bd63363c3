//! Warehouses on an object store (`s3://bucket/prefix`, `az://container/prefix`,
//! `gs://bucket/prefix`): the tables' Parquet files and Delta logs live in the bucket, written and
//! read through `object_store` (the crate deltalake itself reads with), so that the workers of a
//! sharded ingest (`--shard I/N`) on many machines commit into one warehouse. Delta's commit
//! protocol needs a put that fails when the object exists: object_store sends S3's
//! `If-None-Match`, Azure's `If-None-Match: *` and GCS's `ifGenerationMatch=0`, so no lock table
//! is needed.
//!
//! Credentials and endpoints come from each cloud's standard environment variables:
//! - S3: `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT_URL`, and
//!   `AWS_ALLOW_HTTP=true` for a local S3-compatible server;
//! - Azure: `AZURE_STORAGE_ACCOUNT_NAME` with `AZURE_STORAGE_ACCOUNT_KEY` (or a SAS token, or a
//!   service principal's `AZURE_CLIENT_ID` / `AZURE_CLIENT_SECRET` / `AZURE_TENANT_ID`);
//!   `AZURE_STORAGE_USE_EMULATOR=true` and `AZURITE_BLOB_STORAGE_URL` for Azurite;
//! - GCS: `GOOGLE_SERVICE_ACCOUNT` (a key file) or `GOOGLE_SERVICE_ACCOUNT_KEY` (its JSON), or
//!   the machine's application-default credentials.

use super::{Result, WarehouseError};
use deltalake::DeltaResult;
use deltalake::logstore::{
    LogStore, LogStoreFactory, ObjectStoreFactory, ObjectStoreRef, StorageConfig, default_logstore,
    logstore_factories, object_store_factories,
};
use object_store::ObjectStore;
use object_store::aws::AmazonS3Builder;
use object_store::azure::MicrosoftAzureBuilder;
use object_store::gcp::GoogleCloudStorageBuilder;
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

/// For an object-store warehouse, where its credentials and endpoint come from (appended to a
/// failed command's error: the store's own errors do not say).
pub(crate) fn credentials_hint(root: &Path) -> Option<&'static str> {
    match remote_url(root) {
        Ok(Some(url)) => Some(Cloud::of(&url).env_hint()),
        _ => None,
    }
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
    let kind = match scheme {
        "s3" | "s3a" => Cloud::S3,
        "az" | "abfs" | "abfss" => Cloud::Azure,
        "gs" => Cloud::Gcs,
        _ => {
            return Err(bad(format!(
                "unknown scheme {scheme}://; a warehouse is a local folder, s3://bucket/prefix, az://container/prefix or gs://bucket/prefix"
            )));
        }
    };
    let mut url = Url::parse(s).map_err(|e| bad(e.to_string()))?;
    if url.host_str().is_none_or(str::is_empty) {
        return Err(bad(format!(
            "no bucket: expected {scheme}://{}/prefix",
            kind.bucket_word()
        )));
    }
    if !url.path().ends_with('/') {
        url.set_path(&format!("{}/", url.path()));
    }
    Ok(Some(url))
}

/// The object stores a warehouse URL can name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Cloud {
    S3,
    Azure,
    Gcs,
}

impl Cloud {
    fn of(url: &Url) -> Cloud {
        match url.scheme() {
            "az" | "abfs" | "abfss" => Cloud::Azure,
            "gs" => Cloud::Gcs,
            _ => Cloud::S3,
        }
    }
    fn bucket_word(self) -> &'static str {
        match self {
            Cloud::Azure => "container",
            _ => "bucket",
        }
    }
    /// Where its credentials and endpoint come from, for error messages.
    fn env_hint(self) -> &'static str {
        match self {
            Cloud::S3 => "credentials and endpoint come from the AWS_* environment variables",
            Cloud::Azure => {
                "credentials come from the AZURE_STORAGE_* environment variables (AZURE_STORAGE_USE_EMULATOR=true for Azurite)"
            }
            Cloud::Gcs => {
                "credentials come from GOOGLE_SERVICE_ACCOUNT or GOOGLE_SERVICE_ACCOUNT_KEY, or the application-default credentials"
            }
        }
    }
    const SCHEMES: [(&'static str, Cloud); 6] = [
        ("s3://", Cloud::S3),
        ("s3a://", Cloud::S3),
        ("az://", Cloud::Azure),
        ("abfs://", Cloud::Azure),
        ("abfss://", Cloud::Azure),
        ("gs://", Cloud::Gcs),
    ];
}

fn cloud_store(url: &Url) -> object_store::Result<Arc<dyn ObjectStore>> {
    Ok(match Cloud::of(url) {
        Cloud::S3 => Arc::new(AmazonS3Builder::from_env().with_url(url.as_str()).build()?),
        Cloud::Azure => Arc::new(
            MicrosoftAzureBuilder::from_env()
                .with_url(url.as_str())
                .build()?,
        ),
        Cloud::Gcs => Arc::new(
            GoogleCloudStorageBuilder::from_env()
                .with_url(url.as_str())
                .build()?,
        ),
    })
}

/// A new client for the warehouse at `url`.
fn client(url: &Url) -> Result<Arc<dyn ObjectStore>> {
    cloud_store(url).map_err(|e| location_error(url, e))
}

/// A store error about the warehouse at `url`, with where its cloud's credentials come from.
fn location_error(url: &Url, e: object_store::Error) -> WarehouseError {
    WarehouseError::Location {
        location: url.to_string(),
        msg: format!("{e} ({})", Cloud::of(url).env_hint()),
    }
}

impl Remote {
    pub fn open(url: Url) -> Result<Remote> {
        register();
        let store = client(&url)?;
        let prefix =
            StorePath::from_url_path(url.path()).map_err(|e| location_error(&url, e.into()))?;
        Ok(Remote { url, store, prefix })
    }

    /// A client of its own for the same warehouse, for a thread that drives its own runtime.
    /// A client's pooled connections are driven by the runtime that opened them, so a request
    /// of the warehouse's runtime handed a connection opened by a runtime that is idle (a
    /// lease renewer between renewals) waits for its 30 s timeout, retries the same way, and
    /// fails after the 180 s of retries.
    pub fn own_store(&self) -> Result<Arc<dyn ObjectStore>> {
        client(&self.url)
    }

    /// The URL of a table's root.
    pub fn table_url(&self, table: &str) -> Url {
        let mut u = self.url.clone();
        u.set_path(&format!("{}{table}/", self.url.path()));
        u
    }

    /// The object path of `rel` (`/`-separated) under the warehouse root.
    pub fn root_path(&self, rel: &str) -> StorePath {
        rel.split('/')
            .filter(|s| !s.is_empty())
            .fold(self.prefix.clone(), |p, part| p.join(part))
    }

    /// The object path of `rel` (`/`-separated) under a table.
    pub fn path(&self, table: &str, rel: &str) -> StorePath {
        self.root_path(&format!("{table}/{rel}"))
    }
}

/// Teaches deltalake to open tables of these schemes with our stores and its default log store
/// (whose commits are conditional puts), once per process.
fn register() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        for (scheme, _) in Cloud::SCHEMES {
            if let Ok(u) = Url::parse(scheme) {
                object_store_factories().insert(u.clone(), Arc::new(CloudStores));
                logstore_factories().insert(u, Arc::new(PlainLogs));
            }
        }
    });
}

struct CloudStores;

impl ObjectStoreFactory for CloudStores {
    fn parse_url_opts(
        &self,
        url: &Url,
        _config: &StorageConfig,
    ) -> DeltaResult<(ObjectStoreRef, StorePath)> {
        let store = cloud_store(url)?;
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
    fn warehouse_locations_are_folders_or_object_store_urls() {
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
        for (good, scheme) in [("az://c/wh", "az"), ("gs://b/x/wh/", "gs")] {
            let u = remote_url(Path::new(good)).expect(good).expect("url");
            assert_eq!(u.scheme(), scheme);
            assert!(u.path().ends_with("wh/"), "{u}");
        }
        for bad in ["ftp://b/wh", "s3:///wh", "gs:///wh"] {
            let e = remote_url(Path::new(bad)).expect_err(bad).to_string();
            assert!(e.contains(bad.trim_end_matches('/')), "{e}");
        }
    }
}
