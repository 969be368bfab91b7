//! Unit tests of `pool`.

use super::*;

/// `check(cap, script, picks)`: script steps `a` (acquire, hold), `rN`
/// (release lease N answered), `fN` (release lease N failed, out 1 h);
/// the endpoints the acquires got.
fn check(endpoints: usize, cap: usize, script: &str, picks: &[usize]) {
    let pool = Pool::new((0..endpoints).map(|i| format!("http://e{i}/v1")).collect(), cap, false);
    let mut held: Vec<Option<Lease>> = Vec::new();
    let mut got = Vec::new();
    for step in script.split_whitespace() {
        let (op, n) = step.split_at(1);
        match op {
            "a" => {
                let l = pool.acquire(None, None);
                got.push(l.index);
                held.push(Some(l));
            }
            "r" => held[n.parse::<usize>().unwrap()].take().unwrap().finish(Outcome::Answered),
            "f" => {
                let out = Duration::from_secs(3600);
                held[n.parse::<usize>().unwrap()].take().unwrap().finish(Outcome::Failed { out, loss: false })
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
    let pool = Pool::new(vec!["http://a".into()], 4, false);
    pool.acquire(None, None).finish(Outcome::Failed { out: Duration::from_millis(80), loss: false });
    let t0 = Instant::now();
    let l = pool.acquire(None, None);
    assert!(t0.elapsed() >= Duration::from_millis(70), "{:?}", t0.elapsed());
    l.finish(Outcome::Answered);
    assert_eq!(pool.failures(0), 0);
    let pool = Pool::new(vec!["http://a".into(), "http://b".into()], 4, false);
    assert_eq!(pool.acquire(Some(0), None).index, 1);
    // The cap, waited for: a second lease on a one-request endpoint
    // comes when the first returns.
    let pool = Pool::new(vec!["http://a".into()], 1, false);
    std::thread::scope(|s| {
        let first = pool.acquire(None, None);
        let h = s.spawn(|| {
            let t = Instant::now();
            pool.acquire(None, None).finish(Outcome::Answered);
            t.elapsed()
        });
        std::thread::sleep(Duration::from_millis(60));
        first.finish(Outcome::Answered);
        assert!(h.join().unwrap() >= Duration::from_millis(50));
    });
}

/// `converge(latency, windows)`: the limits a limiter (ceiling 64) takes
/// window after window against a server whose latency at `n` held is
/// `latency(n)`, every window full.
fn converge(latency: fn(usize) -> f64, windows: usize) -> Vec<usize> {
    let mut l = Limiter::new(64, true);
    let mut seen = vec![l.limit()];
    for _ in 0..windows {
        let n = l.limit();
        for _ in 0..n.max(WINDOW_ANSWERS_MIN) {
            l.answered(l.epoch(), n, latency(n));
        }
        seen.push(l.limit());
    }
    seen
}

#[test]
fn the_limit_grows_while_the_server_serves_in_parallel_and_not_past_a_queue() {
    // A server with a fixed latency: slow start to the ceiling.
    assert_eq!(converge(|_| 50.0, 8), [1, 2, 4, 8, 16, 32, 64, 64, 64]);
    // Continuous batching (latency x (1 + n / 16)): still the ceiling.
    assert_eq!(converge(|n| 50.0 * (1.0 + n as f64 / 16.0), 8), [1, 2, 4, 8, 16, 32, 64, 64, 64]);
    // One request at a time: latency n x 100 ms; 2 is a queue, so the
    // limit goes back to 1 and probes 2 again, never further.
    assert_eq!(converge(|n| 100.0 * n as f64, 8), [1, 2, 1, 2, 1, 2, 1, 2, 1]);
    // A server that serves 4 at once and queues the rest: the limit
    // finds the knee and stays near it.
    let four = converge(|n| 100.0 * (n as f64 / 4.0).max(1.0), 40);
    assert!(four[10..].iter().all(|&l| (3..=8).contains(&l)), "{four:?}");
}

#[test]
fn losses_halve_once_per_epoch_and_an_unfilled_window_raises_nothing() {
    let mut l = Limiter::new(64, true);
    for _ in 0..5 {
        let n = l.limit();
        for _ in 0..n.max(WINDOW_ANSWERS_MIN) {
            l.answered(l.epoch(), n, 10.0);
        }
    }
    assert_eq!(l.limit(), 32);
    let e = l.epoch();
    l.lost(e);
    l.lost(e);
    assert_eq!(l.limit(), 16, "two timeouts of one epoch halve once");
    // Answers to requests sent before the change do not count.
    for _ in 0..64 {
        l.answered(e, 32, 10.0);
    }
    assert_eq!(l.limit(), 16);
    // After a loss, growth is additive; never above what was held.
    for _ in 0..16 {
        l.answered(l.epoch(), 16, 10.0);
    }
    assert_eq!(l.limit(), 17);
    for _ in 0..17 {
        l.answered(l.epoch(), 3, 10.0);
    }
    assert_eq!(l.limit(), 17, "a window that never reached the limit");
    let off = Limiter::new(8, false);
    assert_eq!(off.limit(), 8);
}

#[test]
fn a_timed_out_request_haunts_its_endpoint_until_a_later_answer_or_its_time() {
    let pool = Pool::new(vec!["http://a".into(), "http://b".into()], 8, false);
    let l = pool.acquire(None, None);
    assert_eq!(l.index, 0);
    let ghost = GhostRef { index: 0, seq: l.seq };
    l.finish(Outcome::TimedOut { ghost: Duration::from_secs(3600) });
    // The call's retry goes elsewhere, and waits rather than go back.
    let retry = pool.acquire(Some(0), Some(ghost));
    assert_eq!(retry.index, 1);
    // Another call may use endpoint 0 (its limit allows; the ghost
    // counts as held there).
    let other = pool.acquire(None, None);
    assert_eq!(other.index, 0);
    other.finish(Outcome::Answered);
    retry.finish(Outcome::Answered);
    let pool1 = Pool::new(vec!["http://a".into()], 8, false);
    let l = pool1.acquire(None, None);
    let ghost = GhostRef { index: 0, seq: l.seq };
    l.finish(Outcome::TimedOut { ghost: Duration::from_millis(80) });
    let t0 = Instant::now();
    pool1.acquire(None, Some(ghost)).finish(Outcome::Answered);
    assert!(t0.elapsed() >= Duration::from_millis(70), "{:?}", t0.elapsed());
    let pool = Pool::new(vec!["http://a".into()], 8, false);
    let l = pool.acquire(None, None);
    let ghost = GhostRef { index: 0, seq: l.seq };
    l.finish(Outcome::TimedOut { ghost: Duration::from_secs(3600) });
    pool.acquire(None, None).finish(Outcome::Answered);
    let t0 = Instant::now();
    pool.acquire(None, Some(ghost)).finish(Outcome::Answered);
    assert!(t0.elapsed() < Duration::from_secs(1), "the later answer laid the ghost");
}

#[test]
fn the_scheduler_bounds_permits() {
    let s = Scheduler {
        state: Mutex::new((2, 0)),
        freed: Condvar::new(),
        traffic: Traffic::default(),
        limits: Mutex::default(),
    };
    let a = s.permit();
    let _b = s.permit();
    assert!(!s.has_room());
    assert_eq!(s.snapshot().in_flight, 2);
    drop(a);
    assert!(s.has_room());
}
