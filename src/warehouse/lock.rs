//! The stage lock that runs rewriting whole tables hold, so that two of them never interleave
//! their commits. On a local warehouse it is an OS file lock on `<root>/.sogm.lock`; on an
//! object store, a lease (`lease`).

use super::{Result, Warehouse, WarehouseError};

/// The stage lock of a warehouse, held while this lives (`Warehouse::lock_stages`).
pub struct StageLock {
    _held: Held,
}

// Held for what dropping them does: closing the file unlocks it, dropping the lease expires it.
#[allow(dead_code)]
enum Held {
    File(std::fs::File),
    Lease(super::lease::Lease),
}

impl Warehouse {
    /// Holds the warehouse's stage lock (`<root>/.sogm.lock`, or on an object store a lease)
    /// until the guard drops or the process dies (an OS file lock, so a killed run never
    /// leaves it held; a lease expires). Runs that rewrite
    /// whole tables (`sogm run`, `annotate`, `cache`) take it; when another process holds it,
    /// this says which and waits.
    pub fn lock_stages(&self, who: &str) -> Result<StageLock> {
        use std::io::{Read, Seek, Write};
        if let Some(r) = &self.remote {
            return Ok(StageLock {
                _held: Held::Lease(super::lease::Lease::take(r, &self.rt, who)?),
            });
        }
        let path = self.root.join(".sogm.lock");
        let io = |e: std::io::Error| WarehouseError::Io {
            path: path.display().to_string(),
            source: e,
        };
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io)?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                // The holder writes its name just after it takes the lock: a read in between
                // finds the file empty, so look again for a moment before naming no one.
                let mut holder = String::new();
                for _ in 0..20 {
                    holder.clear();
                    let _ = f.rewind().and_then(|()| f.read_to_string(&mut holder));
                    if !holder.trim().is_empty() {
                        break;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                eprintln!(
                    "waiting for {} to finish: it holds {}",
                    if holder.trim().is_empty() {
                        "another sogm process"
                    } else {
                        holder.trim()
                    },
                    path.display()
                );
                f.lock().map_err(io)?;
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        f.set_len(0).map_err(io)?;
        f.rewind().map_err(io)?;
        write!(
            f,
            "sogm {who} (pid {}, since unix time {since})",
            std::process::id()
        )
        .map_err(io)?;
        Ok(StageLock {
            _held: Held::File(f),
        })
    }
}
