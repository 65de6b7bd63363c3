//! The warehouse's files beside its tables: `models/` (checkpoints, cards, `aliases.json`),
//! `reports/`, `snapshots/`, `calibration/` and `reruns/`.
//!
//! On a local warehouse they are those folders under the root. On an object store they are
//! objects under the same names in the bucket, and a command works on them in a scratch
//! folder of its own (`files_dir`): `fetch` copies down the file or folder it is about to read,
//! `publish` copies up what it wrote, and the folder is removed when the warehouse closes.
//! So the scratch space holds only what one command touched (a model or two and its
//! reports), never the bucket's years of models. The parent folder is `SOGM_SCRATCH` when
//! set, else the system's temporary folder.
//!
//! A file is published whole (one put per object) and before the stage's `runs` row is
//! committed, so a worker killed in between leaves objects no record points to: the stage
//! runs again and overwrites them.

use super::{Result, Warehouse, WarehouseError};
use object_store::ObjectStoreExt;
use object_store::path::Path as StorePath;
use std::path::{Path, PathBuf};

/// A command's scratch folder for an object-store warehouse's files, removed on drop.
pub(super) struct Scratch {
    dir: PathBuf,
    /// What this command fetched or published: it is current in the scratch folder (a stage
    /// lock keeps other writers out), so fetching it or anything under it again is a no-op.
    current: std::sync::Mutex<Vec<String>>,
}

impl Scratch {
    fn is_current(&self, rel: &str) -> bool {
        let known = self.current.lock().unwrap_or_else(|e| e.into_inner());
        known.iter().any(|k| {
            rel == k
                || rel
                    .strip_prefix(k.as_str())
                    .is_some_and(|r| r.starts_with('/'))
        })
    }
    fn mark(&self, rel: &str) {
        self.current
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(rel.trim_end_matches('/').to_string());
    }
}

impl Scratch {
    pub(super) fn new(url: &url::Url) -> Result<Scratch> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let parent = std::env::var_os("SOGM_SCRATCH")
            .map(PathBuf::from)
            .unwrap_or_else(std::env::temp_dir);
        let tag = &blake3::hash(url.as_str().as_bytes()).to_hex()[..12];
        let dir = parent.join(format!(
            "sogm-{tag}-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).map_err(|e| WarehouseError::Io {
            path: dir.display().to_string(),
            source: e,
        })?;
        Ok(Scratch {
            dir,
            current: Default::default(),
        })
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> WarehouseError + '_ {
    move |e| WarehouseError::Io {
        path: path.display().to_string(),
        source: e,
    }
}

/// Every file under `dir` (or `dir` itself when it is a file), as paths relative to `dir`'s
/// parent-free root `base`.
fn walk(base: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    if dir.is_file() {
        out.push(dir.strip_prefix(base).unwrap_or(dir).to_path_buf());
        return Ok(());
    }
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<std::io::Result<_>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let p = e.path();
        // `<name>.partial` files are writes in progress (`warehouse::replace`).
        if p.extension().is_some_and(|x| x == "partial") {
            continue;
        }
        walk(base, &p, out)?;
    }
    Ok(())
}

impl Warehouse {
    /// The local folder that holds the warehouse's files: the root of a local warehouse, the
    /// command's scratch folder for an object store (see the module doc).
    pub fn files_dir(&self) -> &Path {
        match &self.scratch {
            Some(s) => &s.dir,
            None => &self.root,
        }
    }

    /// The local path of `rel` (`/`-separated, a file or a folder) under `files_dir()`, copied
    /// down from the bucket first on an object store. Something missing there is no error:
    /// the path is returned as it is, for the caller to find absent.
    pub fn fetch(&self, rel: &str) -> Result<PathBuf> {
        let local = self.files_dir().join(rel);
        let (Some(r), Some(scratch)) = (&self.remote, &self.scratch) else {
            return Ok(local);
        };
        if scratch.is_current(rel) {
            return Ok(local);
        }
        let base = r.root_path(rel);
        let serr = |path: &StorePath, e: object_store::Error| WarehouseError::Store {
            path: format!("{}{}", r.url, path.as_ref()),
            source: e,
        };
        let objects: Vec<(StorePath, PathBuf)> = self.rt.block_on(async {
            use futures::TryStreamExt;
            match r.store.head(&base).await {
                Ok(_) => return Ok(vec![(base.clone(), local.clone())]),
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(serr(&base, e)),
            }
            let metas: Vec<_> = r
                .store
                .list(Some(&base))
                .try_collect()
                .await
                .map_err(|e| serr(&base, e))?;
            Ok(metas
                .into_iter()
                .filter_map(|m| {
                    let parts: Vec<String> = m
                        .location
                        .prefix_match(&base)?
                        .map(|p| p.as_ref().to_string())
                        .collect();
                    let to = parts.iter().fold(local.clone(), |p, s| p.join(s));
                    Some((m.location, to))
                })
                .collect())
        })?;
        for (from, to) in objects {
            let bytes = self
                .rt
                .block_on(async { r.store.get(&from).await?.bytes().await })
                .map_err(|e| serr(&from, e))?;
            if let Some(parent) = to.parent() {
                std::fs::create_dir_all(parent).map_err(io(parent))?;
            }
            std::fs::write(&to, &bytes).map_err(io(&to))?;
        }
        scratch.mark(rel);
        Ok(local)
    }

    /// A path as `fetch` makes it local: one under the root of an object-store warehouse
    /// (`s3://bucket/wh/models/<id>`, the name a stage key records) is copied down and its
    /// scratch path returned; any other path is returned as it is.
    pub fn local(&self, path: &Path) -> Result<PathBuf> {
        let (Some(_), Some(p), Some(root)) = (&self.remote, path.to_str(), self.root.to_str())
        else {
            return Ok(path.to_path_buf());
        };
        match p.strip_prefix(root.trim_end_matches('/')) {
            Some(rel) if rel.is_empty() || rel.starts_with('/') => {
                self.fetch(rel.trim_start_matches('/'))
            }
            _ => Ok(path.to_path_buf()),
        }
    }

    /// Copies `rel` (a file, or a folder and everything in it) from `files_dir()` up to the bucket
    /// of an object-store warehouse; nothing to do on a local one.
    pub fn publish(&self, rel: &str) -> Result<()> {
        let Some(r) = &self.remote else {
            return Ok(());
        };
        let local = self.files_dir().join(rel);
        let mut found = Vec::new();
        walk(self.files_dir(), &local, &mut found).map_err(io(&local))?;
        for f in found {
            let rel = f
                .components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/");
            let path = r.root_path(&rel);
            let src = self.files_dir().join(&f);
            let bytes = std::fs::read(&src).map_err(io(&src))?;
            self.rt
                .block_on(async { r.store.put(&path, bytes.into()).await })
                .map_err(|e| WarehouseError::Store {
                    path: format!("{}{rel}", r.url),
                    source: e,
                })?;
        }
        if let Some(s) = &self.scratch {
            s.mark(rel);
        }
        Ok(())
    }

    /// Whether the file `rel` exists (in the bucket, for an object-store warehouse).
    pub fn has_file(&self, rel: &str) -> Result<bool> {
        match &self.remote {
            None => Ok(self.root.join(rel).is_file()),
            Some(r) => {
                let path = r.root_path(rel);
                match self.rt.block_on(async { r.store.head(&path).await }) {
                    Ok(_) => Ok(true),
                    Err(object_store::Error::NotFound { .. }) => Ok(false),
                    Err(e) => Err(WarehouseError::Store {
                        path: format!("{}{rel}", r.url),
                        source: e,
                    }),
                }
            }
        }
    }

    /// The names of the folders directly under the folder `rel` (the bucket's, for an
    /// object-store warehouse), sorted.
    pub fn folders(&self, rel: &str) -> Result<Vec<String>> {
        let mut names: Vec<String> = match &self.remote {
            None => std::fs::read_dir(self.root.join(rel))
                .map(|r| {
                    r.filter_map(|e| e.ok())
                        .filter(|e| e.path().is_dir())
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .collect()
                })
                .unwrap_or_default(),
            Some(r) => {
                let path = r.root_path(rel);
                let listed = self
                    .rt
                    .block_on(async { r.store.list_with_delimiter(Some(&path)).await })
                    .map_err(|e| WarehouseError::Store {
                        path: format!("{}{rel}", r.url),
                        source: e,
                    })?;
                listed
                    .common_prefixes
                    .iter()
                    .filter_map(|p| p.filename().map(str::to_string))
                    .collect()
            }
        };
        names.sort();
        Ok(names)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// A warehouse on an in-memory store: what one command publishes, the next one (another
    /// scratch folder) fetches back byte for byte, file or folder; absent names fetch as
    /// absent; scratch folders go away with their warehouse.
    #[test]
    fn published_files_fetch_back_into_another_commands_scratch() {
        let url = url::Url::parse("s3://bucket/wh/").expect("url");
        let store: Arc<dyn object_store::ObjectStore> =
            Arc::new(object_store::memory::InMemory::new());
        let open = || {
            let remote = super::super::store::Remote {
                url: url.clone(),
                store: store.clone(),
                prefix: StorePath::from("wh"),
            };
            Warehouse::with_remote_for_tests(remote).expect("warehouse")
        };
        let a = open();
        let m = a.files_dir().join("models/abc");
        std::fs::create_dir_all(m.join("sub")).expect("dir");
        std::fs::write(m.join("checkpoint.json"), b"{}").expect("write");
        std::fs::write(m.join("sub/w.bin"), [1u8, 2, 3]).expect("write");
        std::fs::write(m.join("x.partial"), b"half").expect("write");
        a.publish("models/abc").expect("publish");
        assert!(a.has_file("models/abc/checkpoint.json").expect("head"));
        assert!(!a.has_file("models/abc/x.partial").expect("head"));
        assert_eq!(a.folders("models").expect("list"), ["abc"]);
        let gone = a.files_dir().to_path_buf();
        drop(a);
        assert!(!gone.exists(), "scratch removed");

        let b = open();
        let dir = b.fetch("models/abc").expect("fetch");
        assert_eq!(
            std::fs::read(dir.join("sub/w.bin")).expect("read"),
            [1, 2, 3]
        );
        let one = b.fetch("models/abc/checkpoint.json").expect("fetch file");
        assert_eq!(std::fs::read(one).expect("read"), b"{}");
        assert!(!b.fetch("models/none").expect("absent").exists());
        assert!(b.folders("reports").expect("list").is_empty());
        let named = b
            .local(Path::new("s3://bucket/wh/models/abc/checkpoint.json"))
            .expect("local");
        assert_eq!(named, b.files_dir().join("models/abc/checkpoint.json"));
        let elsewhere = Path::new("/opt/models/abc");
        assert_eq!(b.local(elsewhere).expect("local"), elsewhere);
    }
}
