//! A collection's progress on standard error. On a terminal, an indicatif
//! bar redrawn in place (tasks done / total, elapsed, rate, estimated time
//! left, and the served models' traffic); otherwise a plain line every
//! `PROGRESS_LINE_S` seconds (`MAGMA_PROGRESS_S`), so short runs print
//! nothing and the logs of long ones stay short. Both also tick on a clock
//! (`on_a_clock`), so a campaign whose tasks are long still reports.

use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Seconds between plain lines.
const PROGRESS_LINE_S: u64 = 30;
/// How often the clock ticks between tasks.
const PROGRESS_TICK_MS: u64 = 250;
/// Redraws of the bar per second, at most.
const PROGRESS_REDRAW_HZ: u8 = 10;

pub struct Progress {
    run: String,
    /// On a terminal.
    bar: Option<ProgressBar>,
    t0: Instant,
    /// Seconds between plain lines (`PROGRESS_LINE_S`, or `MAGMA_PROGRESS_S`).
    line_s: f64,
    /// (when the last plain line was written, tasks done at the first tick:
    /// the rate counts this invocation's tasks, not those a resumed run had
    /// committed)
    state: Mutex<(Option<Instant>, Option<u32>)>,
    /// The last (done, total) reported, for the clock's ticks.
    last: Mutex<Option<(u32, u32)>>,
    /// The served-model counters at the last line, for answers per second:
    /// (when, answers then, the rate then); redrawn bars keep the rate of
    /// the last second or more.
    traffic: Mutex<(Instant, u64, f64)>,
}

impl Progress {
    pub fn new(run: &str, tty: bool) -> Progress {
        let line_s = std::env::var("MAGMA_PROGRESS_S")
            .ok()
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|s| *s > 0.0)
            .unwrap_or(PROGRESS_LINE_S as f64);
        let bar = tty.then(|| {
            let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr_with_hz(PROGRESS_REDRAW_HZ));
            let style = ProgressStyle::with_template("{prefix} [{bar:24}] {pos}/{len} tasks, {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("#-");
            bar.set_style(style);
            bar.set_prefix(run.to_string());
            bar
        });
        let t0 = Instant::now();
        Progress {
            run: run.to_string(),
            bar,
            t0,
            line_s,
            state: Mutex::new((None, None)),
            last: Mutex::new(None),
            traffic: Mutex::new((t0, 0, 0.0)),
        }
    }

    /// `; requests: ...` once a served model has been called: in flight (of
    /// the `--concurrency` budget), waiting, answers per second since the
    /// last line, retries, endpoint failures (429s among them), and each
    /// endpoint's in-flight limit (by base URL).
    fn requests(&self) -> String {
        let t = magma_models::pool::scheduler().snapshot();
        if t.answered + t.failures == 0 && t.in_flight == 0 {
            return String::new();
        }
        let mut last = self.traffic.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        let window = now.duration_since(last.0).as_secs_f64();
        if window >= self.line_s.min(1.0) {
            *last = (now, t.answered, (t.answered - last.1.min(t.answered)) as f64 / window);
        }
        let rate = last.2;
        // Each endpoint's adaptive in-flight limit: whether the servers
        // take what --concurrency offers.
        let limits: Vec<String> =
            magma_models::pool::scheduler().endpoint_limits().iter().map(|(_, l)| l.to_string()).collect();
        format!(
            "; requests: {} in flight of {}, {} waiting, {rate:.1} answered/s, {} retries, {} failures ({} throttled); \
             endpoint limits: {}",
            t.in_flight,
            t.limit,
            t.waiting,
            t.retries,
            t.failures,
            t.throttled,
            limits.join(", ")
        )
    }

    /// Runs `f` with the progress also ticked every `PROGRESS_TICK_MS`.
    pub fn on_a_clock<R>(&self, f: impl FnOnce() -> R) -> R {
        let running = (Mutex::new(true), Condvar::new());
        std::thread::scope(|s| {
            s.spawn(|| {
                let tick = Duration::from_millis(PROGRESS_TICK_MS);
                let mut on = running.0.lock().unwrap_or_else(|e| e.into_inner());
                while *on {
                    on = running.1.wait_timeout(on, tick).unwrap_or_else(|e| e.into_inner()).0;
                    let last = *self.last.lock().unwrap_or_else(|e| e.into_inner());
                    if let (true, Some((done, total))) = (*on, last) {
                        self.tick(done, total);
                    }
                }
            });
            let r = f();
            *running.0.lock().unwrap_or_else(|e| e.into_inner()) = false;
            running.1.notify_all();
            r
        })
    }

    /// `done` of `total` tasks are finished.
    pub fn tick(&self, done: u32, total: u32) {
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some((done, total));
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let first = *st.1.get_or_insert(done);
        let now = Instant::now();
        if self.bar.is_none() && now.duration_since(st.0.unwrap_or(self.t0)).as_secs_f64() < self.line_s {
            return;
        }
        st.0 = Some(now);
        let secs = self.t0.elapsed().as_secs_f64();
        let rate = (done - first.min(done)) as f64 / secs.max(1e-9);
        let eta = if rate > 0.0 && done < total {
            format!(", {} left", hms((total - done) as f64 / rate))
        } else {
            String::new()
        };
        let summary = format!("{}, {rate:.2} tasks/s{eta}{}", hms(secs), self.requests());
        match &self.bar {
            Some(bar) => {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
                bar.set_message(summary);
            }
            None => errln!("{}: {done}/{total} tasks, {summary}", self.run),
        }
    }

    /// Leaves the bar's last state on the terminal.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.abandon();
        }
    }
}

/// `1h02m03s`, `2m03s` or `3.4s`.
pub fn hms(secs: f64) -> String {
    let s = secs.round() as u64;
    match s {
        _ if s >= 3600 => format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60),
        _ if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{secs:.1}s"),
    }
}
