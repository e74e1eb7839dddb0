//! A model's per-shape plans (buffers and bind groups), built on first use.
//! Beyond `cap` shapes the least recently used plan is dropped, so a loop
//! over a few shapes allocates nothing after its first calls and one over
//! many shapes (changing batch sizes, staggered policy resets) stays bounded.

use crate::error::Result;
use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

/// Plans kept by default: more shapes than a control loop or a bench sweep
/// cycles through.
pub const DEFAULT_PLANS: usize = 16;

pub struct PlanCache<K, P> {
    inner: Mutex<Inner<K, P>>,
}

struct Inner<K, P> {
    /// Each plan with the tick of its last use.
    map: HashMap<K, (Arc<Mutex<P>>, u64)>,
    tick: u64,
    cap: usize,
}

impl<K: Copy + Eq + Hash, P> Default for PlanCache<K, P> {
    fn default() -> Self {
        PlanCache {
            inner: Mutex::new(Inner {
                map: HashMap::new(),
                tick: 0,
                cap: DEFAULT_PLANS,
            }),
        }
    }
}

impl<K: Copy + Eq + Hash, P> PlanCache<K, P> {
    /// The plan for `key`; on a miss `build` makes it (under the cache's
    /// lock, so two threads never build the same plan twice).
    pub fn get_or_build(&self, key: K, build: impl FnOnce() -> Result<P>) -> Result<Arc<Mutex<P>>> {
        let mut c = self.inner.lock().unwrap();
        c.tick += 1;
        let tick = c.tick;
        if let Some((plan, used)) = c.map.get_mut(&key) {
            *used = tick;
            return Ok(plan.clone());
        }
        let plan = Arc::new(Mutex::new(build()?));
        let keep = c.cap.saturating_sub(1);
        c.evict_to(keep);
        c.map.insert(key, (plan.clone(), tick));
        Ok(plan)
    }

    /// Drops every plan; calls in flight keep theirs until they return.
    pub fn clear(&self) {
        self.inner.lock().unwrap().map.clear();
    }

    /// Plans held now.
    pub fn len(&self) -> usize {
        self.inner.lock().unwrap().map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Keeps at most `cap` plans (at least 1), dropping the least recently
    /// used beyond it.
    pub fn set_capacity(&self, cap: usize) {
        let mut c = self.inner.lock().unwrap();
        c.cap = cap.max(1);
        let cap = c.cap;
        c.evict_to(cap);
    }
}

impl<K: Copy + Eq + Hash, P> Inner<K, P> {
    fn evict_to(&mut self, keep: usize) {
        while self.map.len() > keep {
            let oldest = self
                .map
                .iter()
                .min_by_key(|(_, (_, used))| *used)
                .map(|(k, _)| *k);
            match oldest {
                Some(k) => self.map.remove(&k),
                None => break,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn least_recently_used_plans_go_first() {
        let cache: PlanCache<u32, u32> = PlanCache::default();
        cache.set_capacity(2);
        let built = std::cell::Cell::new(0);
        let get = |k: u32| {
            *cache
                .get_or_build(k, || {
                    built.set(built.get() + 1);
                    Ok(k * 10)
                })
                .unwrap()
                .lock()
                .unwrap()
        };
        assert_eq!((get(1), get(2), get(1)), (10, 20, 10));
        assert_eq!(built.get(), 2);
        get(3); // drops 2, the least recently used
        assert_eq!(cache.len(), 2);
        get(1);
        assert_eq!(built.get(), 3);
        get(2);
        assert_eq!(built.get(), 4);
        cache.clear();
        assert!(cache.is_empty());
    }
}
