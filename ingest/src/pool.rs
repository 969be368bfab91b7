//! Keeping model servers busy without drowning them: the campaign's request
//! budget (`Scheduler`), the endpoints of one role (`Pool`), and the
//! counters a progress line shows (`Traffic`).
//!
//! Every attempt of a served call first takes one of the campaign's
//! `--concurrency` permits, then a lease on one endpoint of its pool: the
//! endpoint with the fewest requests outstanding among those below the
//! per-endpoint cap (`MAGMA_OPENAI_INFLIGHT_MAX`) and not out for a backoff,
//! ties to the first listed. An attempt that fails at the endpoint
//! (transport error, timeout, 429, 5xx) takes that endpoint out: until the
//! server's `Retry-After` for a 429, else for the call's backoff doubled per
//! failure in a row of that endpoint. Its retry goes to another endpoint if
//! one is in; it waits for the first to come back otherwise. An answer
//! (any status that is not an endpoint failure) puts the endpoint back at
//! once. Which endpoint answered depends on timing, like latency: it is in
//! the logged request (`url`, each attempt's `endpoint`), never in ids or
//! order.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use crate::concurrent::CONCURRENCY_MAX;

/// Requests one endpoint holds at once, at most (default `CONCURRENCY_MAX`:
/// only `--concurrency` bounds); 1 for a server that serves one request at a
/// time (llama.cpp's Python server).
pub const INFLIGHT_ENV: &str = "MAGMA_OPENAI_INFLIGHT_MAX";

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The campaign's counters since the process started.
#[derive(Default)]
pub struct Traffic {
    /// Attempts holding a campaign permit.
    pub in_flight: AtomicUsize,
    /// Attempts waiting for a permit or an endpoint.
    pub waiting: AtomicUsize,
    /// Attempts that got an answer (any status that is not an endpoint failure).
    pub answered: AtomicU64,
    /// Attempts after a call's first.
    pub retries: AtomicU64,
    /// Attempts that failed at the endpoint.
    pub failures: AtomicU64,
    /// 429s among them.
    pub throttled: AtomicU64,
}

/// What a progress line shows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TrafficSnapshot {
    pub in_flight: usize,
    pub waiting: usize,
    pub limit: usize,
    pub answered: u64,
    pub retries: u64,
    pub failures: u64,
    pub throttled: u64,
}

/// The campaign-wide bound on requests in flight (`--concurrency`), across
/// the policy, the coach and SimUser. One campaign runs per process, so it
/// is the process's.
pub struct Scheduler {
    state: Mutex<(usize, usize)>,
    freed: Condvar,
    pub traffic: Traffic,
}

/// The process's scheduler.
pub fn scheduler() -> &'static Scheduler {
    static S: OnceLock<Scheduler> = OnceLock::new();
    S.get_or_init(|| Scheduler {
        state: Mutex::new((CONCURRENCY_MAX, 0)),
        freed: Condvar::new(),
        traffic: Traffic::default(),
    })
}

/// One attempt's campaign permit, returned on drop.
pub struct Permit<'a>(&'a Scheduler);

impl Drop for Permit<'_> {
    fn drop(&mut self) {
        lock(&self.0.state).1 -= 1;
        self.0.traffic.in_flight.fetch_sub(1, Ordering::SeqCst);
        // One permit freed, one waiter let in: waking every waiter cost a
        // tenth of a campaign's CPU at 64 in flight.
        self.0.freed.notify_one();
    }
}

impl Scheduler {
    /// Sets the permits (`--concurrency`), for the campaign that starts.
    pub fn set_limit(&self, limit: usize) {
        lock(&self.state).0 = limit.max(1);
        self.freed.notify_all();
    }

    pub fn limit(&self) -> usize {
        lock(&self.state).0
    }

    /// Waits for a permit.
    pub fn permit(&self) -> Permit<'_> {
        let mut s = lock(&self.state);
        if s.1 >= s.0 {
            self.traffic.waiting.fetch_add(1, Ordering::SeqCst);
            while s.1 >= s.0 {
                s = self.freed.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            self.traffic.waiting.fetch_sub(1, Ordering::SeqCst);
        }
        s.1 += 1;
        self.traffic.in_flight.fetch_add(1, Ordering::SeqCst);
        Permit(self)
    }

    /// Whether a permit is free and nobody waits for one: more work would
    /// be sent at once.
    pub fn has_room(&self) -> bool {
        let s = lock(&self.state);
        s.1 < s.0 && self.traffic.waiting.load(Ordering::SeqCst) == 0
    }

    pub fn snapshot(&self) -> TrafficSnapshot {
        let t = &self.traffic;
        TrafficSnapshot {
            in_flight: t.in_flight.load(Ordering::SeqCst),
            waiting: t.waiting.load(Ordering::SeqCst),
            limit: self.limit(),
            answered: t.answered.load(Ordering::SeqCst),
            retries: t.retries.load(Ordering::SeqCst),
            failures: t.failures.load(Ordering::SeqCst),
            throttled: t.throttled.load(Ordering::SeqCst),
        }
    }
}

#[derive(Clone, Debug, Default)]
struct Member {
    in_flight: usize,
    /// Out for a backoff until then.
    out_until: Option<Instant>,
    /// Endpoint failures in a row.
    failures: u32,
}

/// The endpoints of one role, as base URLs.
pub struct Pool {
    urls: Vec<String>,
    cap: usize,
    members: Mutex<Vec<Member>>,
    changed: Condvar,
}

/// How an attempt ended, for its endpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Any status that is not an endpoint failure.
    Answered,
    /// An endpoint failure: out for this long (at least).
    Failed(Duration),
}

/// One attempt's hold on one endpoint; `finish` (or drop, as a failure
/// with no backoff) returns it.
pub struct Lease<'a> {
    pool: &'a Pool,
    pub index: usize,
    done: bool,
}

impl Lease<'_> {
    pub fn url(&self) -> &str {
        &self.pool.urls[self.index]
    }

    pub fn finish(mut self, outcome: Outcome) {
        self.done = true;
        self.pool.release(self.index, Some(outcome));
    }
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        if !self.done {
            self.pool.release(self.index, None);
        }
    }
}

impl Pool {
    pub fn new(urls: Vec<String>, cap: usize) -> Pool {
        assert!(!urls.is_empty(), "a pool needs an endpoint");
        let members = Mutex::new(vec![Member::default(); urls.len()]);
        Pool { urls, cap: cap.max(1), members, changed: Condvar::new() }
    }

    pub fn urls(&self) -> &[String] {
        &self.urls
    }

    pub fn len(&self) -> usize {
        self.urls.len()
    }

    pub fn is_empty(&self) -> bool {
        self.urls.is_empty()
    }

    /// Endpoint failures in a row of endpoint `i` (the backoff exponent).
    pub fn failures(&self, i: usize) -> u32 {
        lock(&self.members)[i].failures
    }

    /// Per endpoint: requests outstanding, and seconds left out (if out).
    pub fn status(&self) -> Vec<(usize, Option<f64>)> {
        let now = Instant::now();
        lock(&self.members)
            .iter()
            .map(|m| (m.in_flight, m.out_until.filter(|&t| t > now).map(|t| (t - now).as_secs_f64())))
            .collect()
    }

    /// The endpoint an attempt goes to: the fewest outstanding among those
    /// in and below the cap, ties to the first; `avoid` (the endpoint the
    /// call's last attempt failed at) only if no other is in. Waits while
    /// none is.
    pub fn acquire(&self, avoid: Option<usize>) -> Lease<'_> {
        let mut ms = lock(&self.members);
        loop {
            let now = Instant::now();
            let free = |i: &usize| {
                let m: &Member = &ms[*i];
                m.in_flight < self.cap && m.out_until.is_none_or(|t| t <= now)
            };
            let pick =
                (0..ms.len()).filter(free).min_by_key(|&i| (Some(i) == avoid && ms.len() > 1, ms[i].in_flight, i));
            if let Some(i) = pick {
                ms[i].in_flight += 1;
                return Lease { pool: self, index: i, done: false };
            }
            // Wake when a lease returns or the first endpoint comes back.
            let back = ms.iter().filter(|m| m.in_flight < self.cap).filter_map(|m| m.out_until).min();
            ms = match back {
                Some(t) => {
                    self.changed.wait_timeout(ms, t.saturating_duration_since(now)).unwrap_or_else(|e| e.into_inner()).0
                }
                None => self.changed.wait(ms).unwrap_or_else(|e| e.into_inner()),
            };
        }
    }

    fn release(&self, i: usize, outcome: Option<Outcome>) {
        let mut ms = lock(&self.members);
        let m = &mut ms[i];
        m.in_flight -= 1;
        match outcome {
            Some(Outcome::Answered) => {
                m.failures = 0;
                m.out_until = None;
            }
            Some(Outcome::Failed(d)) => {
                m.failures += 1;
                let until = Instant::now() + d;
                m.out_until = Some(m.out_until.map_or(until, |t| t.max(until)));
            }
            None => {}
        }
        drop(ms);
        self.changed.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `check(cap, script, picks)`: script steps `a` (acquire, hold), `rN`
    /// (release lease N answered), `fN` (release lease N failed, out 1 h);
    /// the endpoints the acquires got.
    fn check(endpoints: usize, cap: usize, script: &str, picks: &[usize]) {
        let pool = Pool::new((0..endpoints).map(|i| format!("http://e{i}/v1")).collect(), cap);
        let mut held: Vec<Option<Lease>> = Vec::new();
        let mut got = Vec::new();
        for step in script.split_whitespace() {
            let (op, n) = step.split_at(1);
            match op {
                "a" => {
                    let l = pool.acquire(None);
                    got.push(l.index);
                    held.push(Some(l));
                }
                "r" => held[n.parse::<usize>().unwrap()].take().unwrap().finish(Outcome::Answered),
                "f" => {
                    held[n.parse::<usize>().unwrap()].take().unwrap().finish(Outcome::Failed(Duration::from_secs(3600)))
                }
                _ => panic!("{step}"),
            }
        }
        assert_eq!(got, picks, "{script}");
    }

    #[test]
    fn fewest_outstanding_first_and_a_failed_endpoint_is_out() {
        check(2, 8, "a a a a", &[0, 1, 0, 1]);
        check(3, 8, "a a r0 a a", &[0, 1, 0, 2]);
        // Endpoint 0 failed: everything goes to 1 while it is out.
        check(2, 8, "a f0 a a a", &[0, 1, 1, 1]);
        // The cap: endpoint 0 full at 1, so 1 takes the rest.
        check(2, 1, "a a r1 a", &[0, 1, 1]);
    }

    #[test]
    fn a_lease_waits_for_the_endpoint_to_come_back_and_retries_avoid_the_failed_one() {
        let pool = Pool::new(vec!["http://a".into()], 4);
        pool.acquire(None).finish(Outcome::Failed(Duration::from_millis(80)));
        let t0 = Instant::now();
        let l = pool.acquire(None);
        assert!(t0.elapsed() >= Duration::from_millis(70), "{:?}", t0.elapsed());
        l.finish(Outcome::Answered);
        assert_eq!(pool.failures(0), 0);
        let pool = Pool::new(vec!["http://a".into(), "http://b".into()], 4);
        assert_eq!(pool.acquire(Some(0)).index, 1);
        // The cap, waited for: a second lease on a one-request endpoint
        // comes when the first returns.
        let pool = Pool::new(vec!["http://a".into()], 1);
        std::thread::scope(|s| {
            let first = pool.acquire(None);
            let h = s.spawn(|| {
                let t = Instant::now();
                pool.acquire(None).finish(Outcome::Answered);
                t.elapsed()
            });
            std::thread::sleep(Duration::from_millis(60));
            first.finish(Outcome::Answered);
            assert!(h.join().unwrap() >= Duration::from_millis(50));
        });
    }

    #[test]
    fn the_scheduler_bounds_permits() {
        let s = Scheduler { state: Mutex::new((2, 0)), freed: Condvar::new(), traffic: Traffic::default() };
        let a = s.permit();
        let _b = s.permit();
        assert!(!s.has_room());
        assert_eq!(s.snapshot().in_flight, 2);
        drop(a);
        assert!(s.has_room());
    }
}
