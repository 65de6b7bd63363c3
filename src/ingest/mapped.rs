//! Logs read through memory-mapped windows instead of `read`: on two cores the ingest's reading
//! thread is its bottleneck, and `read` spent a twelfth of the whole ingest copying the file out
//! of the page cache (issue 3's benchmark, BENCHMARKS.md). `b3sum` and ripgrep map files for the
//! same reason. Windows are mapped one at a time, so the peak RSS stays independent of the log's
//! size, as the ingest promises.

use std::fs::File;

/// Bytes mapped at a time.
pub const WINDOW: u64 = 16 << 20;

/// Maps `len` bytes of `file` at `offset`, read-only and populated in one call; `None` when
/// the file cannot be mapped (the callers then read it).
#[allow(unsafe_code)]
fn map(file: &File, offset: u64, len: u64) -> Option<memmap2::Mmap> {
    let len = usize::try_from(len).ok()?;
    // SAFETY: the map is read-only, owned by its caller, and only ever read as bytes (hashed,
    // decompressed, parsed with bounds checks), so no invariant rests on its contents. If
    // another process truncates the log while it is mapped, the worst case is wrong bytes or a
    // SIGBUS (as for `b3sum`), never corrupt memory; logs being recorded grow, they do not
    // shrink, and only bytes below the length seen at open are mapped.
    unsafe {
        memmap2::MmapOptions::new()
            .offset(offset)
            .len(len)
            .populate()
            .map(file)
            .ok()
    }
}

/// A file of `total` bytes read as ranges, through one window mapped at a time.
pub struct Windows<'f> {
    file: &'f File,
    total: u64,
    start: u64,
    map: Option<memmap2::Mmap>,
}

impl<'f> Windows<'f> {
    /// `None` when the file cannot be mapped at all.
    pub fn new(file: &'f File, total: u64) -> Option<Windows<'f>> {
        let mut w = Windows {
            file,
            total,
            start: 0,
            map: None,
        };
        if total > 0 {
            w.range(0, 0)?;
        }
        Some(w)
    }

    /// The `len` bytes at `pos`, or `None` when they lie past the end (or mapping failed).
    /// A range that crosses the current window maps a new one starting at `pos`, large enough
    /// for the range.
    pub fn range(&mut self, pos: u64, len: u64) -> Option<&[u8]> {
        let end = pos.checked_add(len).filter(|&e| e <= self.total)?;
        let inside = self
            .map
            .as_ref()
            .is_some_and(|m| pos >= self.start && end <= self.start + m.len() as u64);
        if !inside {
            // Unmap first, so two windows are never resident together.
            self.map = None;
            let n = (self.total - pos).min(WINDOW.max(len));
            self.map = Some(map(self.file, pos, n)?);
            self.start = pos;
        }
        let m = self.map.as_deref()?;
        let a = usize::try_from(pos - self.start).ok()?;
        m.get(a..a + usize::try_from(len).ok()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn ranges_across_windows_equal_the_file_bytes() {
        let path = std::env::temp_dir().join(format!("sogm-mapped-{}", std::process::id()));
        let bytes: Vec<u8> = (0..(WINDOW + 5000)).map(|i| (i * 7 % 251) as u8).collect();
        File::create(&path).unwrap().write_all(&bytes).unwrap();
        let file = File::open(&path).unwrap();
        let mut w = Windows::new(&file, bytes.len() as u64).unwrap();
        let total = bytes.len() as u64;
        for (pos, len) in [
            (0, 10),
            (WINDOW - 3, 9),
            (WINDOW + 4990, 10),
            (5, 0),
            (17, WINDOW + 100),
        ] {
            let got = w.range(pos, len).unwrap();
            assert_eq!(
                got,
                &bytes[pos as usize..(pos + len) as usize],
                "range {pos}+{len}"
            );
        }
        assert!(w.range(total - 4, 5).is_none(), "a range past the end");
        assert!(w.range(u64::MAX, 2).is_none(), "an overflowing range");
        std::fs::remove_file(&path).unwrap();
    }
}
