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
pub const DEFAULT_PLANS: usize = 32;

pub struct PlanCache<K, P> {
    inner: Mutex<Inner<K, P>>,
    /// The model's submit bound and cancel switch, given to every plan's
    /// recorder.
    pub submits: Arc<super::recorder::Submits>,
}

/// One shape's plan, built once by the first caller; the cache's lock is
/// not held while it builds, so calls of other shapes go on meanwhile.
type Slot<P> = Arc<Mutex<Option<Arc<Mutex<P>>>>>;

struct Inner<K, P> {
    /// Each slot with the tick of its last use.
    map: HashMap<K, (Slot<P>, u64)>,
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
            submits: Arc::default(),
        }
    }
}

impl<K: Copy + Eq + Hash, P> PlanCache<K, P> {
    /// The plan for `key`; on a miss `build` makes it. Two callers of one
    /// new shape build it once (the second waits on that shape's slot);
    /// callers of other shapes do not wait.
    pub fn get_or_build(&self, key: K, build: impl FnOnce() -> Result<P>) -> Result<Arc<Mutex<P>>> {
        let slot = {
            let mut c = self.inner.lock().unwrap();
            c.tick += 1;
            let tick = c.tick;
            match c.map.get_mut(&key) {
                Some((slot, used)) => {
                    *used = tick;
                    slot.clone()
                }
                None => {
                    let keep = c.cap.saturating_sub(1);
                    c.evict_to(keep);
                    let slot: Slot<P> = Default::default();
                    c.map.insert(key, (slot.clone(), tick));
                    slot
                }
            }
        };
        let mut s = slot.lock().unwrap();
        if let Some(plan) = s.as_ref() {
            return Ok(plan.clone());
        }
        match build() {
            Ok(plan) => {
                let plan = Arc::new(Mutex::new(plan));
                *s = Some(plan.clone());
                Ok(plan)
            }
            Err(e) => {
                drop(s);
                // A failed build leaves no slot behind (the next call retries).
                let mut c = self.inner.lock().unwrap();
                if c.map.get(&key).is_some_and(|(v, _)| Arc::ptr_eq(v, &slot)) {
                    c.map.remove(&key);
                }
                Err(e)
            }
        }
    }

    /// Drops every plan; calls in flight keep theirs until they return.
    pub fn clear(&self) {
        self.inner.lock().unwrap().map.clear();
    }

    /// Shapes held now.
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

/// The memory report of one call shape (CleanDiffuser, Decision Diffuser):
/// `build` makes its plan once, whose buffers are counted and dropped again,
/// beside the model's `weight_bytes`; `chunks` reads the plan's chunk count.
pub fn call_memory<P>(
    gpu: &super::Gpu,
    batch: usize,
    weight_bytes: u64,
    build: impl FnOnce() -> Result<P>,
    chunks: impl FnOnce(&P) -> usize,
) -> Result<serde_json::Value> {
    let before = gpu.created.bytes();
    let plan = build()?;
    let call = gpu.created.bytes().saturating_sub(before);
    Ok(serde_json::json!({
        "batch": batch,
        "chunks": chunks(&plan),
        "weights_bytes": weight_bytes,
        "call_bytes": call,
        "total_bytes": weight_bytes + call,
        "max_binding_bytes": gpu.max_binding(),
    }))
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
        // A failed build leaves nothing behind.
        assert!(cache
            .get_or_build(9, || Err(crate::Error::TooLarge("test".into())))
            .is_err());
        assert!(cache.is_empty());
    }

    #[test]
    fn a_slow_build_blocks_only_its_own_shape() {
        use std::sync::mpsc;
        let cache: Arc<PlanCache<u32, u32>> = Arc::default();
        let (started_tx, started_rx) = mpsc::channel();
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let slow = {
            let cache = cache.clone();
            std::thread::spawn(move || {
                *cache
                    .get_or_build(1, || {
                        started_tx.send(()).unwrap();
                        release_rx.recv().unwrap();
                        Ok(10)
                    })
                    .unwrap()
                    .lock()
                    .unwrap()
            })
        };
        started_rx.recv().unwrap();
        // Shape 1 is still building: shape 2 is served meanwhile.
        assert_eq!(
            *cache.get_or_build(2, || Ok(20)).unwrap().lock().unwrap(),
            20
        );
        release_tx.send(()).unwrap();
        assert_eq!(slow.join().unwrap(), 10);
        // Built once: a second caller of shape 1 gets the same plan.
        assert_eq!(
            *cache.get_or_build(1, || Ok(99)).unwrap().lock().unwrap(),
            10
        );
    }
}
