//! Files replaced whole: written beside the target (`<name>.partial`) and renamed over it, so a
//! process killed at any moment leaves the old file or the new one, never half of either. The
//! small records sogm rewrites in place (checkpoint and selection records, learning curves,
//! model cards, aliases, cached neighbour limits, the maintenance record, the nightly report)
//! all go through here.

use std::path::{Path, PathBuf};

/// Replaces `path` with `bytes`. On failure, the file that failed (the `.partial` one when
/// writing it failed, `path` when the rename did) and why.
pub(crate) fn replace(
    path: &Path,
    bytes: impl AsRef<[u8]>,
) -> Result<(), (PathBuf, std::io::Error)> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(|e| (tmp.clone(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| (path.to_path_buf(), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replaced_file_holds_the_new_bytes_and_nothing_is_left_beside_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("record.json");
        std::fs::write(&path, "old").expect("write");
        replace(&path, "new").expect("replace");
        assert_eq!(std::fs::read_to_string(&path).expect("read"), "new");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, ["record.json"]);
        let (failed, _) = replace(&dir.path().join("no/such/dir/x.json"), "x").expect_err("no dir");
        assert!(failed.ends_with("x.json.partial"), "{}", failed.display());
    }
}
