//! Replicas of a warehouse for reruns (`sogm rerun`): a local copy of some tables at pinned
//! versions, and per-session digests of data files to compare what a replay wrote.

use super::{Result, Staged, Table, Warehouse, WarehouseError, session_of};
use object_store::ObjectStoreExt;
use std::collections::BTreeMap;
use std::path::Path;

impl Warehouse {
    /// A new local warehouse at `dest` whose tables `pins` hold exactly the files of this
    /// one's at those versions (hard links where the file system allows, else copies; from an object store, downloads), each as
    /// one commit; the other tables start empty. What a stage replays on (`sogm rerun`).
    pub fn clone_at(&self, dest: &Path, pins: &BTreeMap<Table, u64>) -> Result<Warehouse> {
        let out = Warehouse::open(dest)?;
        out.require_local("a rerun's replay warehouse")?;
        for (&t, &v) in pins {
            let mut adds = Vec::new();
            for rel in self.files(t, Some(v))? {
                let (from, to) = (self.table_dir(t).join(&rel), out.table_dir(t).join(&rel));
                let io = |e: std::io::Error| WarehouseError::Io {
                    path: to.display().to_string(),
                    source: e,
                };
                if let Some(parent) = to.parent() {
                    std::fs::create_dir_all(parent).map_err(io)?;
                }
                if self.remote.is_some() {
                    std::fs::write(&to, self.data_file_bytes(t, &rel)?).map_err(io)?;
                } else if std::fs::hard_link(&from, &to).is_err() {
                    std::fs::copy(&from, &to).map_err(io)?;
                }
                let size = std::fs::metadata(&to).map_err(io)?.len() as i64;
                let rows = {
                    use parquet::file::reader::FileReader;
                    let f = std::fs::File::open(&to).map_err(io)?;
                    parquet::file::reader::SerializedFileReader::new(f)
                        .map(|r| r.metadata().file_metadata().num_rows())
                        .map_err(|e| WarehouseError::Read {
                            path: to.display().to_string(),
                            msg: e.to_string(),
                        })?
                };
                let session = session_of(&rel).to_string();
                adds.push(Staged {
                    table: t,
                    rel_path: rel,
                    size,
                    rows,
                    partition: t
                        .partition_columns()
                        .into_iter()
                        .map(|c| (c, session.clone()))
                        .collect(),
                });
            }
            if !adds.is_empty() {
                out.commit(t, &adds, &[])?;
            }
        }
        Ok(out)
    }

    /// The bytes of one data file of `table` (from the bucket, on an object store).
    fn data_file_bytes(&self, table: Table, rel: &str) -> Result<Vec<u8>> {
        match &self.remote {
            None => {
                let path = self.table_dir(table).join(rel);
                std::fs::read(&path).map_err(|e| WarehouseError::Io {
                    path: path.display().to_string(),
                    source: e,
                })
            }
            Some(r) => self
                .rt
                .block_on(async { r.store.get(&r.path(table.name(), rel)).await?.bytes().await })
                .map(|b| b.to_vec())
                .map_err(|e| WarehouseError::Store {
                    path: self.file_location(table, rel),
                    source: e,
                }),
        }
    }

    /// Per session, a BLAKE3 digest of the bytes of its data files in a table at a version
    /// (latest when None), in part order: equal digests mean byte-identical files, whatever
    /// attempt folders they sit in.
    pub fn session_digests(
        &self,
        table: Table,
        version: Option<u64>,
    ) -> Result<BTreeMap<String, String>> {
        let mut by: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
        for rel in self.files(table, version)? {
            let name = rel.rsplit('/').next().unwrap_or("").to_string();
            by.entry(session_of(&rel).to_string())
                .or_default()
                .push((name, rel));
        }
        let mut out = BTreeMap::new();
        for (session, mut files) in by {
            files.sort();
            let mut h = blake3::Hasher::new();
            for (name, rel) in files {
                let bytes = self.data_file_bytes(table, &rel)?;
                h.update(&(name.len() as u64).to_le_bytes());
                h.update(name.as_bytes());
                h.update(&(bytes.len() as u64).to_le_bytes());
                h.update(&bytes);
            }
            out.insert(session, h.finalize().to_hex()[..16].to_string());
        }
        Ok(out)
    }
}
