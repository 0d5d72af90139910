//! Which server trains. Several servers may share one PostgreSQL database; exactly one of
//! them, the holder of the `training` lease ([`crate::store::leases`]), runs the training
//! scheduler. On SQLite there is one server per database file, and it trains. Every server started with `--update-interval` asks for the lease every third
//! of [`LEASE_TTL`]: the holder renews it, the others stand by. A holder that dies stops
//! renewing, and a standby takes over within [`LEASE_TTL`] and a third; one that stops
//! cleanly gives the lease up at once.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::store::Store;

/// The lease of the training scheduler.
pub const TRAINING_LEASE: &str = "training";

/// How long a lease lasts unless renewed.
pub const LEASE_TTL: Duration = Duration::from_secs(15);

/// This server's claim to the training lease. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Leadership {
    holder: Arc<str>,
    held: Arc<AtomicBool>,
    ttl: Duration,
}

impl Default for Leadership {
    fn default() -> Self {
        Leadership::new(LEASE_TTL)
    }
}

impl Leadership {
    /// A claim under a name unique to this process (`host:pid:random`).
    pub fn new(ttl: Duration) -> Leadership {
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .or_else(|| std::env::var("HOSTNAME").ok())
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "host".into());
        let holder = format!(
            "{host}:{}:{:08x}",
            std::process::id(),
            rand::random::<u32>()
        );
        Leadership {
            holder: holder.into(),
            held: Arc::new(AtomicBool::new(false)),
            ttl,
        }
    }

    /// This server's holder name.
    pub fn holder(&self) -> &str {
        &self.holder
    }

    /// Whether this server holds the lease (as of its last renewal).
    pub fn held(&self) -> bool {
        self.held.load(Ordering::Acquire)
    }

    /// Asks for the lease once: takes it when free or expired, renews it when held. On
    /// taking it, the runs a dead holder left `running` are marked failed first, so the
    /// scheduler never sees them as in progress.
    pub async fn renew(&self, store: &Store) -> bool {
        if store.backend() == crate::store::Backend::Sqlite {
            // One server per SQLite file: it trains. A lease left by its own last run (killed
            // before it could give it up) must not hold it back.
            self.held.store(true, Ordering::Release);
            return true;
        }
        match store
            .acquire_lease(TRAINING_LEASE, &self.holder, self.ttl)
            .await
        {
            Ok(true) => {
                if !self.held() {
                    match store.fail_interrupted_runs().await {
                        Ok(n) if n > 0 => tracing::warn!(
                            runs = n,
                            "training runs the previous holder left running marked failed"
                        ),
                        Ok(_) => {}
                        Err(e) => {
                            tracing::error!(error = %e, "marking interrupted training runs");
                            return false;
                        }
                    }
                    tracing::info!(holder = %self.holder, "took the training lease: this server trains");
                    self.held.store(true, Ordering::Release);
                }
                true
            }
            Ok(false) => {
                if self.held.swap(false, Ordering::AcqRel) {
                    tracing::warn!(holder = %self.holder, "lost the training lease: standing by");
                }
                false
            }
            Err(e) => {
                // Without the database no run can be registered anyway; stop starting them.
                if self.held.swap(false, Ordering::AcqRel) {
                    tracing::warn!(error = %e, "cannot renew the training lease: standing by");
                }
                false
            }
        }
    }

    /// Renews the lease every third of its duration, in the background.
    pub fn spawn(self, store: Store) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            loop {
                self.renew(&store).await;
                tokio::time::sleep(self.ttl / 3).await;
            }
        })
    }

    /// Gives the lease up (a clean stop).
    pub async fn release(&self, store: &Store) {
        if self.held.swap(false, Ordering::AcqRel)
            && let Err(e) = store.release_lease(TRAINING_LEASE, &self.holder).await
        {
            tracing::warn!(error = %e, "releasing the training lease");
        }
    }
}
