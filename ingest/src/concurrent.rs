//! Tasks in flight at once, for servers with continuous batching: a batch's
//! tasks run on their own threads, each into its own in-memory sink, and the
//! batch writer then receives every task's events in task order. Ids and
//! `log_time` are assigned per task by its `Recorder`, so neither depends on
//! which request came back first. A `Gate` bounds the tasks in flight across
//! all batches.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex};

/// Bound on `--concurrency`.
pub const CONCURRENCY_MAX: usize = 256;

/// A counting semaphore.
pub struct Gate {
    free: Mutex<usize>,
    freed: Condvar,
}

impl Gate {
    pub fn new(permits: usize) -> Gate {
        assert!(permits > 0, "a gate needs a permit");
        Gate { free: Mutex::new(permits), freed: Condvar::new() }
    }

    /// Runs `f` holding one permit.
    pub fn with<R>(&self, f: impl FnOnce() -> R) -> R {
        {
            let mut free = self.free.lock().expect("gate lock");
            while *free == 0 {
                free = self.freed.wait(free).expect("gate lock");
            }
            *free -= 1;
        }
        struct Release<'a>(&'a Gate);
        impl Drop for Release<'_> {
            fn drop(&mut self) {
                *self.0.free.lock().expect("gate lock") += 1;
                self.0.freed.notify_one();
            }
        }
        let _release = Release(self);
        f()
    }
}

/// `f` over `items` on up to `threads` threads, each call under a permit of
/// `gate`; the results in the order of `items`, whatever order they finish.
pub fn map_ordered<T: Sync, R: Send>(items: &[T], threads: usize, gate: &Gate, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<R>>> = items.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= items.len() {
                        break;
                    }
                    let r = gate.with(|| f(&items[i]));
                    *slots[i].lock().expect("slot lock") = Some(r);
                }
            });
        }
    });
    slots.into_iter().map(|m| m.into_inner().expect("slot lock").expect("every item ran")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn results_keep_item_order_and_the_gate_bounds_flight() {
        let gate = Gate::new(2);
        let inflight = AtomicUsize::new(0);
        let peak = AtomicUsize::new(0);
        let items: Vec<u64> = (0..8).collect();
        let out = map_ordered(&items, 8, &gate, |&i| {
            let now = inflight.fetch_add(1, Ordering::SeqCst) + 1;
            peak.fetch_max(now, Ordering::SeqCst);
            // Later items finish first.
            std::thread::sleep(Duration::from_millis(20 - 2 * i));
            inflight.fetch_sub(1, Ordering::SeqCst);
            i * 10
        });
        assert_eq!(out, (0..8).map(|i| i * 10).collect::<Vec<_>>());
        assert_eq!(peak.load(Ordering::SeqCst), 2);
    }
}
