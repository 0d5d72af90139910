//! Leases: a job that only one server may do at a time (the training scheduler) is done by
//! the holder of its lease. The holder renews it before it expires; when the holder dies
//! it stops renewing, and another server takes the lease once it has expired. Expiry is
//! judged by each server's wall clock, so servers on several machines need synchronised
//! clocks (NTP) to well under the lease's duration.

use std::time::Duration;

use sqlx::Row;

use super::models::now_ms;
use super::{Store, StoreError};

/// A lease as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    /// Who holds (or last held) it.
    pub holder: String,
    /// When this holder took it, unix ms.
    pub acquired_at_ms: i64,
    /// When it lapses unless renewed, unix ms.
    pub expires_at_ms: i64,
}

impl Store {
    /// Takes lease `name` for `holder` when it is free or expired, or renews it when
    /// `holder` has it; either way it then runs until `ttl` from now. Returns whether
    /// `holder` holds it. One statement, so two servers asking at once cannot both win.
    pub async fn acquire_lease(
        &self,
        name: &str,
        holder: &str,
        ttl: Duration,
    ) -> Result<bool, StoreError> {
        let _guard = self.write_guard().await;
        let now = now_ms();
        let won: Option<String> = sqlx::query_scalar(
            "INSERT INTO leases (name, holder, acquired_at_ms, expires_at_ms) \
             VALUES ($1, $2, $3, $4) \
             ON CONFLICT (name) DO UPDATE SET \
             acquired_at_ms = CASE WHEN leases.holder = excluded.holder \
               THEN leases.acquired_at_ms ELSE excluded.acquired_at_ms END, \
             holder = excluded.holder, expires_at_ms = excluded.expires_at_ms \
             WHERE leases.holder = excluded.holder OR leases.expires_at_ms < $3 \
             RETURNING holder",
        )
        .bind(name)
        .bind(holder)
        .bind(now)
        .bind(now + ttl.as_millis() as i64)
        .fetch_optional(&self.pool)
        .await?;
        Ok(won.is_some())
    }

    /// Gives lease `name` up if `holder` has it (a clean stop: another server may take it
    /// at once instead of after it expires).
    pub async fn release_lease(&self, name: &str, holder: &str) -> Result<(), StoreError> {
        let _guard = self.write_guard().await;
        sqlx::query("DELETE FROM leases WHERE name = $1 AND holder = $2")
            .bind(name)
            .bind(holder)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Lease `name` as stored (it may have expired).
    pub async fn lease(&self, name: &str) -> Result<Option<Lease>, StoreError> {
        let row =
            sqlx::query("SELECT holder, acquired_at_ms, expires_at_ms FROM leases WHERE name = $1")
                .bind(name)
                .fetch_optional(&self.pool)
                .await?;
        row.map(|r| -> Result<Lease, StoreError> {
            Ok(Lease {
                holder: r.try_get("holder")?,
                acquired_at_ms: r.try_get("acquired_at_ms")?,
                expires_at_ms: r.try_get("expires_at_ms")?,
            })
        })
        .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::testing::store_pairs;

    #[tokio::test]
    async fn one_holder_at_a_time_and_the_next_takes_over_on_expiry_or_release() {
        let dir = tempfile::tempdir().unwrap();
        let long = Duration::from_secs(60);
        for (a, b) in store_pairs(dir.path()).await {
            // Many servers asking at once: exactly one wins.
            let tasks: Vec<_> = (0..6)
                .map(|i| {
                    let s = if i % 2 == 0 { a.clone() } else { b.clone() };
                    tokio::spawn(
                        async move { s.acquire_lease("job", &format!("h{i}"), long).await },
                    )
                })
                .collect();
            let mut winners = Vec::new();
            for (i, t) in tasks.into_iter().enumerate() {
                if t.await.unwrap().unwrap() {
                    winners.push(format!("h{i}"));
                }
            }
            assert_eq!(winners.len(), 1, "{:?}: {winners:?}", a.backend());
            let first = winners[0].clone();
            let held = b.lease("job").await.unwrap().unwrap();
            assert_eq!(held.holder, first);
            // Renewing keeps the acquisition time; others are turned away.
            assert!(a.acquire_lease("job", &first, long).await.unwrap());
            assert_eq!(
                b.lease("job").await.unwrap().unwrap().acquired_at_ms,
                held.acquired_at_ms
            );
            assert!(!b.acquire_lease("job", "other", long).await.unwrap());
            // A released lease is free at once.
            b.release_lease("job", "not-the-holder").await.unwrap();
            assert!(!b.acquire_lease("job", "other", long).await.unwrap());
            a.release_lease("job", &first).await.unwrap();
            assert!(
                b.acquire_lease("job", "other", Duration::ZERO)
                    .await
                    .unwrap()
            );
            // An expired lease goes to the next server that asks.
            tokio::time::sleep(Duration::from_millis(5)).await;
            assert!(a.acquire_lease("job", "third", long).await.unwrap());
            assert!(!b.acquire_lease("job", "other", long).await.unwrap());
            assert_eq!(a.lease("job").await.unwrap().unwrap().holder, "third");
            assert!(a.lease("nothing").await.unwrap().is_none());
        }
    }
}
