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

/// Bound on `--concurrency`: requests in flight across a campaign.
pub const CONCURRENCY_MAX: usize = 256;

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
    /// Each endpoint's current in-flight limit, by base URL (for the
    /// progress line).
    limits: Mutex<std::collections::BTreeMap<String, usize>>,
}

/// The process's scheduler.
pub fn scheduler() -> &'static Scheduler {
    static S: OnceLock<Scheduler> = OnceLock::new();
    S.get_or_init(|| Scheduler {
        state: Mutex::new((CONCURRENCY_MAX, 0)),
        freed: Condvar::new(),
        traffic: Traffic::default(),
        limits: Mutex::default(),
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

    /// Each endpoint's in-flight limit, by base URL, as its pool last set it.
    pub fn endpoint_limits(&self) -> Vec<(String, usize)> {
        lock(&self.limits).iter().map(|(u, l)| (u.clone(), *l)).collect()
    }

    fn note_limit(&self, url: &str, limit: usize) {
        lock(&self.limits).insert(url.to_string(), limit);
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

/// The adaptive in-flight limit of one endpoint (`Limiter`): its rule's
/// constants. See the module's documentation and ARCHITECTURE.md.
///
/// The limit an endpoint starts at (TCP's initial window): one request, so
/// a server that serves one at a time is never handed a queue it has not
/// shown it can take.
pub const LIMIT_INITIAL: usize = 1;
/// Answers a window holds at least (a window is also at least the limit's
/// worth: one round trip); its means smooth requests of unequal cost.
pub const WINDOW_ANSWERS_MIN: usize = 4;
/// A window is congested when, against the reference window, its mean
/// latency grew by more than this share of the growth of its mean requests
/// held: `l / l_ref > 1 + ELASTICITY_MAX * (n / n_ref - 1)`. A server that
/// serves the added requests one after another has an elasticity of 1 (its
/// throughput did not grow); one with a fixed latency 0; a continuous
/// batcher whose latency is `d * (1 + n / K)` stays below 0.75 up to `n =
/// 3 K`. Past it, the added requests buy less than a quarter of their share
/// of throughput, and only queue.
pub const ELASTICITY_MAX: f64 = 0.75;
/// The multiplicative decrease on a congested window.
pub const DECREASE: f64 = 0.75;
/// The multiplicative decrease on a timeout or a 429 (TCP's loss).
pub const LOSS_DECREASE: f64 = 0.5;
/// `0` turns the adaptive limit off: every endpoint is held at its cap
/// (`MAGMA_OPENAI_INFLIGHT_MAX`, else `--concurrency`).
pub const ADAPTIVE_ENV: &str = "MAGMA_OPENAI_ADAPTIVE";

/// An endpoint's in-flight limit, adapted by AIMD to what it sustains.
///
/// Answers are grouped in windows of `max(limit, WINDOW_ANSWERS_MIN)`
/// answers to requests sent since the last change of limit (an epoch;
/// older ones describe the old limit); a window's `n` is the mean of the
/// requests its requests found held at the endpoint when sent (themselves
/// included), its `l` their mean latency. A window is compared with the
/// reference window (`ELASTICITY_MAX`) when it held more. Congested: the
/// limit is multiplied by `DECREASE`, slow start ends, and the next window
/// is the new reference. Otherwise the window becomes the reference if
/// there is none, in slow start, or once it holds twice the reference's
/// `n` (so the comparison stays local to the current level), and, if the
/// endpoint was full during it (some request found the limit's worth
/// held), the limit doubles in slow start and grows by one after; a window
/// that was not full raises nothing (a limit is raised only once reached).
/// A timeout or a 429 multiplies the limit by `LOSS_DECREASE`, once per
/// epoch. The limit stays in `1..=ceiling`; it starts at `LIMIT_INITIAL`.
#[derive(Clone, Debug)]
pub struct Limiter {
    limit: usize,
    ceiling: usize,
    adaptive: bool,
    slow_start: bool,
    /// The reference window's mean held and mean latency (ms).
    reference: Option<(f64, f64)>,
    epoch: u64,
    answers: usize,
    latency_ms_sum: f64,
    held_sum: usize,
    full: bool,
}

impl Limiter {
    pub fn new(ceiling: usize, adaptive: bool) -> Limiter {
        let ceiling = ceiling.max(1);
        Limiter {
            limit: if adaptive { LIMIT_INITIAL.min(ceiling) } else { ceiling },
            ceiling,
            adaptive,
            slow_start: true,
            reference: None,
            epoch: 0,
            answers: 0,
            latency_ms_sum: 0.0,
            held_sum: 0,
            full: false,
        }
    }

    pub fn limit(&self) -> usize {
        self.limit
    }

    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    fn set(&mut self, limit: usize) {
        self.limit = limit.clamp(1, self.ceiling);
        self.epoch += 1;
        self.answers = 0;
        self.latency_ms_sum = 0.0;
        self.held_sum = 0;
        self.full = false;
    }

    /// An answer to a request sent in `epoch` while the endpoint held
    /// `held` requests (itself included), after `latency_ms`.
    pub fn answered(&mut self, epoch: u64, held: usize, latency_ms: f64) {
        if !self.adaptive || epoch != self.epoch {
            return;
        }
        self.answers += 1;
        self.latency_ms_sum += latency_ms;
        self.held_sum += held;
        self.full |= held >= self.limit;
        if self.answers < self.limit.max(WINDOW_ANSWERS_MIN) {
            return;
        }
        let l = self.latency_ms_sum / self.answers as f64;
        let n = self.held_sum as f64 / self.answers as f64;
        let congested = match self.reference {
            Some((n_ref, l_ref)) if n > n_ref => l / l_ref > 1.0 + ELASTICITY_MAX * (n / n_ref - 1.0),
            _ => false,
        };
        let next = if congested {
            self.slow_start = false;
            self.reference = None;
            (self.limit as f64 * DECREASE) as usize
        } else {
            if self.slow_start || self.reference.is_none_or(|(n_ref, _)| n >= 2.0 * n_ref) {
                self.reference = Some((n, l));
            }
            match (self.full, self.slow_start) {
                (false, _) => self.limit,
                (true, true) => self.limit * 2,
                (true, false) => self.limit + 1,
            }
        };
        self.set(next);
    }

    /// Lowers the ceiling (the campaign's `--concurrency`: a limit above
    /// what can be offered says nothing).
    pub fn cap_at(&mut self, ceiling: usize) {
        self.ceiling = ceiling.max(1);
        if self.limit > self.ceiling {
            self.set(self.ceiling);
        }
    }

    /// A timeout or a 429 of a request sent in `epoch`.
    pub fn lost(&mut self, epoch: u64) {
        if !self.adaptive || epoch != self.epoch {
            return;
        }
        self.slow_start = false;
        self.reference = None;
        self.set((self.limit as f64 * LOSS_DECREASE) as usize);
    }
}

/// A timed-out request the endpoint may still be working on: it holds a
/// slot until the endpoint answers a request sent after it (a server that
/// serves in arrival order has then finished it) or for one more timeout.
#[derive(Clone, Debug)]
struct Ghost {
    seq: u64,
    until: Instant,
}

#[derive(Clone, Debug)]
struct Member {
    in_flight: usize,
    /// Out for a backoff until then.
    out_until: Option<Instant>,
    /// Endpoint failures in a row.
    failures: u32,
    limiter: Limiter,
    ghosts: Vec<Ghost>,
    /// Requests sent so far (each lease's `seq`).
    sent: u64,
}

impl Member {
    /// Requests held: leases and live ghosts.
    fn held(&self, now: Instant) -> usize {
        self.in_flight + self.ghosts.iter().filter(|g| g.until > now).count()
    }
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
    /// An endpoint failure: out for this long (at least); `loss` (a 429)
    /// also lowers the limit.
    Failed { out: Duration, loss: bool },
    /// No answer within the timeout after the connection was made: the
    /// server is slow, not dead. The limit is lowered and the request
    /// stays a ghost for `ghost` (one timeout) unless an answer to a later
    /// request comes first; the endpoint is not taken out.
    TimedOut { ghost: Duration },
}

/// A ghost a retry waits out: endpoint `index`, request `seq`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GhostRef {
    pub index: usize,
    pub seq: u64,
}

/// One attempt's hold on one endpoint; `finish` (or drop, as a failure
/// with no backoff) returns it.
pub struct Lease<'a> {
    pool: &'a Pool,
    pub index: usize,
    /// The endpoint's request number.
    pub seq: u64,
    epoch: u64,
    held: usize,
    sent: Instant,
    done: bool,
}

impl Lease<'_> {
    pub fn url(&self) -> &str {
        &self.pool.urls[self.index]
    }

    pub fn finish(mut self, outcome: Outcome) {
        self.done = true;
        self.pool.release(&self, Some(outcome));
    }
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        if !self.done {
            self.pool.release(self, None);
        }
    }
}

impl Pool {
    /// A pool whose endpoints hold at most `cap` requests each; `adaptive`:
    /// each endpoint's limit adapts below that (`Limiter`).
    pub fn new(urls: Vec<String>, cap: usize, adaptive: bool) -> Pool {
        assert!(!urls.is_empty(), "a pool needs an endpoint");
        let cap = cap.max(1);
        let member = Member {
            in_flight: 0,
            out_until: None,
            failures: 0,
            limiter: Limiter::new(cap, adaptive),
            ghosts: Vec::new(),
            sent: 0,
        };
        for u in &urls {
            scheduler().note_limit(u, member.limiter.limit());
        }
        let members = Mutex::new(vec![member; urls.len()]);
        Pool { urls, cap, members, changed: Condvar::new() }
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

    /// Each endpoint's current in-flight limit.
    pub fn limits(&self) -> Vec<usize> {
        lock(&self.members).iter().map(|m| m.limiter.limit()).collect()
    }

    /// The endpoint an attempt goes to: the fewest held among those in and
    /// below their limit, ties to the first; `avoid` (the endpoint the
    /// call's last attempt failed at) only if no other is in; never an
    /// endpoint while `ghost` (the call's own timed-out request there) is
    /// alive. Waits while none is.
    pub fn acquire(&self, avoid: Option<usize>, ghost: Option<GhostRef>) -> Lease<'_> {
        let mut ms = lock(&self.members);
        loop {
            let now = Instant::now();
            for m in ms.iter_mut() {
                m.ghosts.retain(|g| g.until > now);
            }
            let haunted = |i: usize, ms: &[Member]| {
                ghost.is_some_and(|g| g.index == i && ms[i].ghosts.iter().any(|h| h.seq == g.seq))
            };
            let free = |i: &usize| {
                let m: &Member = &ms[*i];
                m.held(now) < m.limiter.limit().min(self.cap)
                    && m.out_until.is_none_or(|t| t <= now)
                    && !haunted(*i, &ms)
            };
            let pick =
                (0..ms.len()).filter(free).min_by_key(|&i| (Some(i) == avoid && ms.len() > 1, ms[i].held(now), i));
            if let Some(i) = pick {
                let m = &mut ms[i];
                m.in_flight += 1;
                m.sent += 1;
                let held = m.held(now);
                return Lease {
                    pool: self,
                    index: i,
                    seq: m.sent,
                    epoch: m.limiter.epoch(),
                    held,
                    sent: now,
                    done: false,
                };
            }
            // Wake when a lease returns, or an endpoint comes back, or a
            // ghost expires.
            let back = ms
                .iter()
                .flat_map(|m| m.out_until.into_iter().chain(m.ghosts.iter().map(|g| g.until)))
                .filter(|&t| t > now)
                .min();
            ms = match back {
                Some(t) => {
                    self.changed.wait_timeout(ms, t.saturating_duration_since(now)).unwrap_or_else(|e| e.into_inner()).0
                }
                None => self.changed.wait(ms).unwrap_or_else(|e| e.into_inner()),
            };
        }
    }

    fn release(&self, lease: &Lease<'_>, outcome: Option<Outcome>) {
        let mut ms = lock(&self.members);
        let m = &mut ms[lease.index];
        m.in_flight -= 1;
        let now = Instant::now();
        let before = m.limiter.limit();
        let was_out = m.out_until.is_some_and(|t| t > now);
        match outcome {
            Some(Outcome::Answered) => {
                m.failures = 0;
                m.out_until = None;
                // The endpoint answered a later request: in arrival order,
                // it is done with the ones abandoned before it.
                m.ghosts.retain(|g| g.seq > lease.seq);
                let latency_ms = now.duration_since(lease.sent).as_secs_f64() * 1000.0;
                m.limiter.answered(lease.epoch, lease.held, latency_ms);
            }
            Some(Outcome::Failed { out, loss }) => {
                m.failures += 1;
                let until = now + out;
                m.out_until = Some(m.out_until.map_or(until, |t| t.max(until)));
                if loss {
                    m.limiter.lost(lease.epoch);
                }
            }
            Some(Outcome::TimedOut { ghost }) => {
                m.failures += 1;
                m.ghosts.push(Ghost { seq: lease.seq, until: now + ghost });
                m.limiter.lost(lease.epoch);
            }
            None => {}
        }
        m.limiter.cap_at(self.cap.min(scheduler().limit()));
        let after = m.limiter.limit();
        let back = was_out && m.out_until.is_none();
        // While a ghost lives, a waiter may be barred from the freed slot
        // (its own ghost is there) when another is not.
        let haunted = ms.iter().any(|m| !m.ghosts.is_empty());
        drop(ms);
        if after != before {
            scheduler().note_limit(&self.urls[lease.index], after);
        }
        // One slot freed: one waiter woken, as every waiter can take it
        // (waking all of them, each to find the slot taken, cost a campaign
        // at 256 in flight half its throughput); all when the limit grew,
        // the endpoint came back or a ghost may bar the one woken.
        if after > before || back || haunted {
            self.changed.notify_all();
        } else {
            self.changed.notify_one();
        }
    }
}

#[cfg(test)]
mod tests;
