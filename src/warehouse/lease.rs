//! The stage lock of an object-store warehouse: a lease taken with the one atomic operation
//! every store offers, a put that fails when the object exists (the one Delta commits use).
//!
//! Leases are objects `<root>/_sogm/stage-lock/<generation>.json`, generations counting up.
//! The newest generation holds the lock while its `expires_unix_ms` is ahead; its holder
//! rewrites it every third of the lease, from a thread of its own, and expires it when done.
//! To take the lock, a process creates the generation after the newest once that one is
//! released or expired: of two that try at once, the store lets exactly one create it. A
//! holder killed with SIGKILL stops renewing, so the next run waits at most one lease
//! (`SOGM_LEASE_S`, 60 s by default) and takes over; older generations are deleted by the
//! holder after it.
//!
//! The renewing thread drives a runtime of its own, and so a client of its own: a pooled HTTP
//! connection is served by the runtime that opened it, and one opened by the renewer, idle
//! between renewals, would stall any request of the warehouse's runtime it was lent to.
//!
//! What a lease cannot do is stop a holder that stalled past its lease (a suspended machine)
//! from committing after another took over: its renewal then finds a newer generation and
//! says so on stderr. Delta's conditional commits still keep every table consistent; only the
//! two stages' versions interleave.

use super::store::Remote;
use super::{Result, WarehouseError};
use object_store::path::Path as StorePath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const DIR: &str = "_sogm/stage-lock";

fn lease_ms() -> i64 {
    std::env::var("SOGM_LEASE_S")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| *s > 0.0)
        .map_or(60_000, |s| (s * 1e3) as i64)
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// A held lease; dropping it releases the lock.
pub(crate) struct Lease {
    stop: Arc<AtomicBool>,
    renewer: Option<std::thread::JoinHandle<()>>,
}

fn body(who: &str, expires_ms: i64) -> String {
    serde_json::json!({
        "holder": format!("sogm {who} (pid {})", std::process::id()),
        "expires_unix_ms": expires_ms,
    })
    .to_string()
}

/// The generations present, oldest first.
async fn generations(store: &dyn ObjectStore, dir: &StorePath) -> object_store::Result<Vec<u64>> {
    use futures::TryStreamExt;
    let metas: Vec<_> = store.list(Some(dir)).try_collect().await?;
    let mut g: Vec<u64> = metas
        .iter()
        .filter_map(|m| m.location.filename()?.strip_suffix(".json")?.parse().ok())
        .collect();
    g.sort_unstable();
    Ok(g)
}

impl Lease {
    /// Takes the lock of the warehouse at `r`, waiting while another holds it.
    pub(crate) fn take(r: &Remote, rt: &tokio::runtime::Runtime, who: &str) -> Result<Lease> {
        let dir = r.root_path(DIR);
        let err = |e: object_store::Error| WarehouseError::Store {
            path: format!("{}{DIR}/", r.url),
            source: e,
        };
        // Built before the lock is taken, so that a failure leaves no lease behind to expire.
        let own = r.own_store()?;
        let mut said = false;
        loop {
            let gens = rt
                .block_on(generations(r.store.as_ref(), &dir))
                .map_err(err)?;
            let next = match gens.last() {
                None => 0,
                Some(&g) => {
                    let path = dir.clone().join(format!("{g:020}.json"));
                    let held = match rt.block_on(async { r.store.get(&path).await?.bytes().await })
                    {
                        Ok(b) => serde_json::from_slice::<serde_json::Value>(&b).ok(),
                        // A newer holder removed it after the listing: list again.
                        Err(object_store::Error::NotFound { .. }) => continue,
                        Err(e) => return Err(err(e)),
                    };
                    let live = held.as_ref().and_then(|v| v["expires_unix_ms"].as_i64());
                    if let (Some(v), Some(exp)) = (&held, live)
                        && exp > now_ms()
                    {
                        if !said {
                            eprintln!(
                                "waiting for {} to finish: it holds the stage lease {}{DIR}/{g:020}.json",
                                v["holder"].as_str().unwrap_or("another sogm process"),
                                r.url
                            );
                            said = true;
                        }
                        std::thread::sleep(Duration::from_millis(500));
                        continue;
                    }
                    g + 1
                }
            };
            let path = dir.clone().join(format!("{next:020}.json"));
            let put = rt.block_on(r.store.put_opts(
                &path,
                body(who, now_ms() + lease_ms()).into(),
                PutOptions::from(PutMode::Create),
            ));
            match put {
                Ok(_) => {
                    // The generations before ours are expired or released.
                    for g in gens {
                        let _ =
                            rt.block_on(r.store.delete(&dir.clone().join(format!("{g:020}.json"))));
                    }
                    return Ok(Lease::renewing(own, path, dir, next, who));
                }
                // Another process created it first: look again.
                Err(object_store::Error::AlreadyExists { .. }) => continue,
                Err(e) => return Err(err(e)),
            }
        }
    }

    /// Renews the lease from a thread with its own runtime and `store` (a client no other
    /// runtime uses: see [`Remote::own_store`]), and releases it when stopped.
    fn renewing(
        store: Arc<dyn ObjectStore>,
        path: StorePath,
        dir: StorePath,
        generation: u64,
        who: &str,
    ) -> Lease {
        let stop = Arc::new(AtomicBool::new(false));
        let (flag, who) = (stop.clone(), who.to_string());
        let renewer = std::thread::spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            let every = Duration::from_millis((lease_ms() / 3).max(1) as u64);
            let mut next = std::time::Instant::now() + every;
            while !flag.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                if std::time::Instant::now() < next {
                    continue;
                }
                next += every;
                let newest = rt.block_on(generations(store.as_ref(), &dir)).ok();
                if newest
                    .as_ref()
                    .and_then(|g| g.last())
                    .is_some_and(|g| *g > generation)
                {
                    eprintln!(
                        "warning: the stage lease {path} expired and another process took the lock; this run's commits may interleave with its"
                    );
                    break;
                }
                let _ = rt.block_on(store.put(&path, body(&who, now_ms() + lease_ms()).into()));
            }
            // Released by expiring it now, not by deleting it: the newest generation must
            // stay, or a process that listed before the release could count from an older one.
            let _ = rt.block_on(store.put(&path, body("(released)", 0).into()));
        });
        Lease {
            stop,
            renewer: Some(renewer),
        }
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.renewer.take() {
            let _ = h.join();
        }
    }
}
