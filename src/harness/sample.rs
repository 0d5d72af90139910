//! A bounded uniform sample that threads share: how the fast collection path keeps at most
//! `--max-images` examples in memory however many interactions a run collects.
//!
//! Bottom-k sampling: every offered item comes with a uniform random 64-bit key, and the
//! sample keeps the `cap` items with the smallest keys seen so far. Any subset of `cap` of
//! the offered items is equally likely, so it is a uniform sample without replacement of
//! everything offered, across stages as well as threads. Which items are kept depends on the
//! keys alone, not on the order in which the offers arrive: collector threads that draw their
//! keys from seeded generators keep the same items however they interleave.

use std::collections::BinaryHeap;
use std::sync::{Mutex, MutexGuard};

/// An item with its key, ordered by the key alone (the heap's largest key on top).
#[derive(Debug)]
struct Keyed<T> {
    key: u64,
    item: T,
}

impl<T> PartialEq for Keyed<T> {
    fn eq(&self, other: &Self) -> bool {
        self.key == other.key
    }
}
impl<T> Eq for Keyed<T> {}
impl<T> PartialOrd for Keyed<T> {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl<T> Ord for Keyed<T> {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.key.cmp(&other.key)
    }
}

/// A uniform sample of at most `cap` of the items offered to it (see the module
/// documentation).
#[derive(Debug)]
pub struct Sample<T> {
    heap: BinaryHeap<Keyed<T>>,
    cap: usize,
    seen: u64,
}

impl<T> Sample<T> {
    /// An empty sample that keeps at most `cap` items.
    pub fn new(cap: usize) -> Self {
        Sample {
            heap: BinaryHeap::new(),
            cap,
            seen: 0,
        }
    }

    /// Items offered so far (kept or not).
    pub fn seen(&self) -> u64 {
        self.seen
    }

    /// Most items it keeps.
    pub fn cap(&self) -> usize {
        self.cap
    }

    /// Items kept.
    pub fn len(&self) -> usize {
        self.heap.len()
    }

    /// Whether an offer with `key` would be kept now. Once the sample is full the answer
    /// only ever turns from yes to no, so a "no" stays true while other offers arrive.
    pub fn wants(&self, key: u64) -> bool {
        self.cap > 0
            && (self.heap.len() < self.cap || self.heap.peek().is_some_and(|top| key < top.key))
    }

    /// Offers one item under `key`; `make` builds it, and is called only when the item is
    /// kept. Returns whether it was kept (it may be evicted by a later, smaller key).
    pub fn offer(&mut self, key: u64, make: impl FnOnce() -> T) -> bool {
        self.seen += 1;
        if !self.wants(key) {
            return false;
        }
        if self.heap.len() == self.cap {
            self.heap.pop();
        }
        self.heap.push(Keyed { key, item: make() });
        true
    }

    /// Offers one item to a sample that several threads share. `make` runs outside the
    /// lock (building an example copies an image), and only when the key would be kept at
    /// the time of the first look; the item is then inserted if it still is.
    pub fn offer_shared(sample: &Mutex<Self>, key: u64, make: impl FnOnce() -> T) -> bool {
        let item = lock(sample).wants(key).then(make);
        let mut s = lock(sample);
        match item {
            Some(x) => s.offer(key, || x),
            None => {
                s.seen += 1;
                false
            }
        }
    }

    /// The kept items in the order of their keys: the same order for the same keys, however
    /// the offers arrived.
    pub fn items(&self) -> Vec<&T> {
        let mut kept: Vec<&Keyed<T>> = self.heap.iter().collect();
        kept.sort_unstable_by_key(|k| k.key);
        kept.into_iter().map(|k| &k.item).collect()
    }

    /// The kept items with their keys, in the order of the keys (what a checkpoint saves).
    pub fn keyed(&self) -> Vec<(u64, &T)> {
        let mut kept: Vec<(u64, &T)> = self.heap.iter().map(|k| (k.key, &k.item)).collect();
        kept.sort_unstable_by_key(|&(key, _)| key);
        kept
    }

    /// The sample that [`Sample::keyed`] and [`Sample::seen`] described: `items` kept under
    /// their keys, `seen` offered in all. Fails when `items` holds more than `cap` items or
    /// more than `seen`, or a key twice, since no run of offers leaves such a sample.
    pub fn restore(cap: usize, seen: u64, items: Vec<(u64, T)>) -> Result<Self, String> {
        if items.len() > cap || items.len() as u64 > seen {
            return Err(format!(
                "{} items kept by a sample of capacity {cap} that saw {seen}",
                items.len()
            ));
        }
        let n = items.len();
        let heap: BinaryHeap<Keyed<T>> = items
            .into_iter()
            .map(|(key, item)| Keyed { key, item })
            .collect();
        let mut keys: Vec<u64> = heap.iter().map(|k| k.key).collect();
        keys.sort_unstable();
        keys.dedup();
        if keys.len() != n {
            return Err("a sampling key occurs twice".into());
        }
        Ok(Sample { heap, cap, seen })
    }
}

/// Locks a shared sample; a thread that panicked while holding it left a consistent heap
/// (every change is one push or one pop), so the poison is ignored.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::Sample;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Mutex;

    /// Stages of 3000, 1000 and 12,000 items offered to one sample of 2000 leave a uniform
    /// sample of all 16,000: each stage's share of the kept items is its share of the items.
    #[test]
    fn stages_offered_to_one_sample_are_sampled_uniformly() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut s: Sample<u32> = Sample::new(2000);
        let mut next = 0u32;
        for n in [3000u32, 1000, 12_000] {
            for _ in 0..n {
                s.offer(rng.random(), || next);
                next += 1;
            }
            assert_eq!(s.len(), 2000);
        }
        assert_eq!(s.seen(), 16_000);
        let mut kept: Vec<u32> = s.items().into_iter().copied().collect();
        kept.sort_unstable();
        kept.dedup();
        assert_eq!(kept.len(), 2000, "no item twice");
        let share =
            |lo: u32, hi: u32| kept.iter().filter(|x| (lo..hi).contains(x)).count() as f64 / 2000.0;
        // Expected 0.1875, 0.0625, 0.75 (binomial sd ≤ 0.01).
        assert!((share(0, 3000) - 0.1875).abs() < 0.04, "{}", share(0, 3000));
        assert!(
            (share(3000, 4000) - 0.0625).abs() < 0.03,
            "{}",
            share(3000, 4000)
        );
        assert!(
            (share(4000, 16_000) - 0.75).abs() < 0.04,
            "{}",
            share(4000, 16_000)
        );
    }

    #[test]
    fn a_sample_under_its_capacity_keeps_everything_in_key_order() {
        let mut s: Sample<u32> = Sample::new(100);
        for i in 0..70u32 {
            assert!(s.offer(u64::from(1000 - i), || i));
        }
        assert_eq!(s.len(), 70);
        let kept: Vec<u32> = s.items().into_iter().copied().collect();
        assert_eq!(kept, (0..70).rev().collect::<Vec<_>>());
    }

    /// A restored sample goes on as the original does: the same items kept after more
    /// offers, the same count seen.
    #[test]
    fn a_restored_sample_continues_like_the_original() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let offers: Vec<u64> = (0..500).map(|_| rng.random()).collect();
        let mut a: Sample<u64> = Sample::new(50);
        for &k in &offers[..200] {
            a.offer(k, || k);
        }
        let saved: Vec<(u64, u64)> = a.keyed().into_iter().map(|(k, &v)| (k, v)).collect();
        let mut b = Sample::restore(50, a.seen(), saved).unwrap();
        for &k in &offers[200..] {
            a.offer(k, || k);
            b.offer(k, || k);
        }
        assert_eq!(a.seen(), b.seen());
        assert_eq!(a.items(), b.items());
        assert!(Sample::restore(1, 5, vec![(1, 1u8), (2, 2)]).is_err());
        assert!(Sample::restore(5, 1, vec![(1, 1u8), (2, 2)]).is_err());
        assert!(Sample::restore(5, 5, vec![(1, 1u8), (1, 2)]).is_err());
    }

    /// An item whose key is not among the smallest is never built, and a full sample keeps
    /// exactly the `cap` smallest keys.
    #[test]
    fn only_kept_items_are_built() {
        let mut s: Sample<u64> = Sample::new(3);
        let mut built = 0;
        for key in [50u64, 10, 40, 60, 30, 70, 20] {
            s.offer(key, || {
                built += 1;
                key
            });
        }
        // 50, 10, 40 fill it; 60 and 70 are never built; 30 and 20 are.
        assert_eq!(built, 5);
        assert_eq!(s.seen(), 7);
        assert_eq!(
            s.items().into_iter().copied().collect::<Vec<_>>(),
            [10, 20, 30]
        );
        assert!(!s.wants(30) && s.wants(29));
        let mut empty: Sample<u64> = Sample::new(0);
        assert!(!empty.offer(1, || unreachable!("a sample of capacity 0 builds nothing")));
    }

    /// Four threads offering the same keyed items in their own interleaving keep exactly what
    /// one thread offering them in order keeps.
    #[test]
    fn threads_sharing_a_sample_keep_what_one_thread_keeps() {
        let keys: Vec<Vec<u64>> = (0..4u64)
            .map(|t| {
                let mut rng = ChaCha8Rng::seed_from_u64(t);
                (0..5000).map(|_| rng.random()).collect()
            })
            .collect();
        let mut alone: Sample<(usize, usize)> = Sample::new(500);
        for (t, ks) in keys.iter().enumerate() {
            for (i, &k) in ks.iter().enumerate() {
                alone.offer(k, || (t, i));
            }
        }
        let shared: Mutex<Sample<(usize, usize)>> = Mutex::new(Sample::new(500));
        std::thread::scope(|scope| {
            for (t, ks) in keys.iter().enumerate() {
                let shared = &shared;
                scope.spawn(move || {
                    for (i, &k) in ks.iter().enumerate() {
                        Sample::offer_shared(shared, k, || (t, i));
                    }
                });
            }
        });
        let shared = shared.into_inner().unwrap();
        assert_eq!(shared.seen(), 20_000);
        assert_eq!(shared.items(), alone.items());
    }
}
