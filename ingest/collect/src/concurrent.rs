//! Tasks in flight at once, for servers with continuous batching: a batch's
//! tasks run on their own threads, each into its own in-memory sink, and the
//! batch writer then receives every task's events in task order. Ids and
//! `log_time` are assigned per task by its `Recorder`, so neither depends on
//! which request came back first. A `Gate` bounds the tasks in flight across
//! all batches: `--concurrency` of them, and more (up to its ceiling) while
//! the campaign's request budget (`pool::scheduler`) has room, so tasks that
//! are between requests do not leave the servers idle.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

pub use magma_models::pool::CONCURRENCY_MAX;

/// How often a task held back by `Gate::elastic` looks for room again
/// (room appears when a request returns, which the gate is not told of).
const ROOM_POLL: Duration = Duration::from_millis(2);

/// A counting semaphore: `permits` holders at once, or up to `ceiling`
/// while `room()` says more work would be sent at once. Waiters are let in
/// in arrival order (a condition variable wakes them in any order, and a
/// task left waiting long lengthens the campaign's tail).
pub struct Gate {
    permits: usize,
    ceiling: usize,
    room: fn() -> bool,
    state: Mutex<GateState>,
    freed: Condvar,
}

#[derive(Default)]
struct GateState {
    held: usize,
    /// Waiters' arrival numbers.
    queue: BTreeSet<u64>,
    arrivals: u64,
}

impl Gate {
    pub fn new(permits: usize) -> Gate {
        Gate::elastic(permits, permits, || false)
    }

    pub fn elastic(permits: usize, ceiling: usize, room: fn() -> bool) -> Gate {
        assert!(permits > 0, "a gate needs a permit");
        Gate {
            permits,
            ceiling: ceiling.max(permits),
            room,
            state: Mutex::new(GateState::default()),
            freed: Condvar::new(),
        }
    }

    /// Runs `f` holding one permit.
    pub fn with<R>(&self, f: impl FnOnce() -> R) -> R {
        {
            let mut st = self.state.lock().expect("gate lock");
            let me = st.arrivals;
            st.arrivals += 1;
            st.queue.insert(me);
            loop {
                let first = st.queue.first() == Some(&me);
                if first && (st.held < self.permits || (st.held < self.ceiling && (self.room)())) {
                    break;
                }
                st = if st.held < self.ceiling {
                    self.freed.wait_timeout(st, ROOM_POLL).expect("gate lock").0
                } else {
                    self.freed.wait(st).expect("gate lock")
                };
            }
            st.queue.remove(&me);
            st.held += 1;
        }
        // The next waiter may be let in too.
        self.freed.notify_all();
        struct Release<'a>(&'a Gate);
        impl Drop for Release<'_> {
            fn drop(&mut self) {
                self.0.state.lock().expect("gate lock").held -= 1;
                self.0.freed.notify_all();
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

    #[test]
    fn an_elastic_gate_goes_past_its_permits_only_while_there_is_room() {
        // `check(room, peak)`: 2 permits, a ceiling of 5, 8 holders.
        fn check(room: fn() -> bool, want: usize) {
            let gate = Gate::elastic(2, 5, room);
            let (inflight, peak) = (AtomicUsize::new(0), AtomicUsize::new(0));
            let items: Vec<u64> = (0..8).collect();
            map_ordered(&items, 8, &gate, |_| {
                peak.fetch_max(inflight.fetch_add(1, Ordering::SeqCst) + 1, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(30));
                inflight.fetch_sub(1, Ordering::SeqCst);
            });
            assert_eq!(peak.load(Ordering::SeqCst), want);
        }
        check(|| false, 2);
        check(|| true, 5);
    }

    #[test]
    fn waiters_are_let_in_in_arrival_order() {
        // One permit, held until four waiters queue one after the other.
        let gate = Gate::new(1);
        let order = Mutex::new(Vec::new());
        // Arrivals only grow (the queue drains once the permit is back).
        let queued = |n: u64| gate.state.lock().unwrap().arrivals > n;
        let wait_until = |c: &dyn Fn() -> bool| {
            while !c() {
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        std::thread::scope(|s| {
            s.spawn(|| gate.with(|| wait_until(&|| queued(4))));
            wait_until(&|| gate.state.lock().unwrap().held == 1);
            for (n, i) in [3u64, 9, 1, 7].into_iter().enumerate() {
                let (gate, order) = (&gate, &order);
                s.spawn(move || gate.with(|| order.lock().unwrap().push(i)));
                wait_until(&|| queued(n as u64 + 1));
            }
        });
        assert_eq!(order.into_inner().unwrap(), [3, 9, 1, 7]);
    }
}
