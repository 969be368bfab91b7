//! Whether a served model's endpoint is up: a dead server is an error, a
//! garbage answer is data.
//!
//! Every call of an `openai:` client ends in an answer (any 2xx, or a status
//! that is about the request, such as 400 for a context that is too long)
//! or in an endpoint failure: a transport error or timeout, 429 or 5xx after
//! every retry, or 401/403/404 (wrong key, URL or model name). `Health`
//! counts endpoint failures in a row; an answer resets the count. At
//! `failures_max` in a row (`MAGMA_OPENAI_FAILURES_MAX`, default
//! `FAILURES_MAX_DEFAULT`; 0 turns the bound off) the endpoint is down for
//! good: later calls are not sent, and the campaign stops with a one-line
//! error. Fewer failures in a row are data: logged model calls with a
//! `parse_error`, format failures of the policy.
//!
//! `Watch` is what a campaign holds: the endpoints of its policy, coach and
//! SimUser. A batch whose last calls failed is held back from its commit
//! until an endpoint answers again (then it commits) or is declared down
//! (then it is dropped and `--resume` runs it again), so the calls that
//! began an outage never reach a committed batch.

use std::sync::Mutex;

use crate::error::{Error, Result};

/// Endpoint failures in a row after which a campaign stops.
pub const FAILURES_MAX_DEFAULT: u32 = 5;

/// One endpoint's run of failures.
#[derive(Debug)]
pub struct Health {
    endpoint: String,
    failures_max: u32,
    state: Mutex<State>,
}

#[derive(Debug, Default)]
struct State {
    /// Endpoint failures since the last answer.
    streak: u32,
    /// Set once the streak reached the bound; never cleared.
    down: Option<String>,
}

impl Health {
    pub fn new(endpoint: &str, failures_max: u32) -> Health {
        Health { endpoint: endpoint.to_string(), failures_max, state: Mutex::new(State::default()) }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records the end of one call: `None` if the endpoint answered, else
    /// why it did not.
    pub fn record(&self, failure: Option<&str>) {
        let mut s = self.state();
        let Some(why) = failure else {
            s.streak = 0;
            return;
        };
        s.streak += 1;
        if self.failures_max > 0 && s.streak >= self.failures_max && s.down.is_none() {
            s.down = Some(format!("model endpoint {} failed {} calls in a row (last: {why})", self.endpoint, s.streak));
        }
    }

    /// Why the endpoint is down, once it is.
    pub fn down(&self) -> Option<String> {
        self.state().down.clone()
    }

    /// Whether the endpoint's last call ended in an answer (or the bound is
    /// off, so failures are data whatever follows).
    pub fn settled(&self) -> bool {
        self.failures_max == 0 || self.state().streak == 0
    }
}

/// The served endpoints of one campaign.
#[derive(Default)]
pub struct Watch<'a> {
    endpoints: Vec<&'a Health>,
}

impl<'a> Watch<'a> {
    pub fn new(endpoints: impl IntoIterator<Item = Option<&'a Health>>) -> Watch<'a> {
        Watch { endpoints: endpoints.into_iter().flatten().collect() }
    }

    /// The first endpoint that is down, as an error.
    pub fn check(&self) -> Result<()> {
        match self.endpoints.iter().find_map(|h| h.down()) {
            Some(why) => Err(Error::ModelServer(why)),
            None => Ok(()),
        }
    }

    /// Whether a batch that ended now may commit: no endpoint is in the
    /// middle of a run of failures.
    pub fn settled(&self) -> bool {
        self.endpoints.iter().all(|h| h.settled())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `check(bound, calls, down_after)`: `calls` as `.` (answer) and `x`
    /// (endpoint failure); the call after which the endpoint is down, if any.
    fn check(bound: u32, calls: &str, down_after: Option<usize>) {
        let h = Health::new("openai:http://h/v1#m", bound);
        let mut got = None;
        for (i, c) in calls.chars().enumerate() {
            h.record(if c == 'x' { Some("transport: refused") } else { None });
            if got.is_none() && h.down().is_some() {
                got = Some(i);
            }
        }
        assert_eq!(got, down_after, "bound {bound}, calls {calls}");
    }

    #[test]
    fn failures_in_a_row_trip_answers_reset_and_down_is_final() {
        check(3, "xx.xx.xx.", None);
        check(3, "..xxx", Some(4));
        check(1, ".x", Some(1));
        check(3, "xxx...", Some(2));
        check(0, "xxxxxxxxxx", None);
        let h = Health::new("e", 2);
        h.record(Some("a"));
        assert!(!h.settled());
        h.record(Some("b"));
        h.record(None);
        assert_eq!(h.down().unwrap(), "model endpoint e failed 2 calls in a row (last: b)");
        let w = Watch::new([Some(&h), None]);
        assert!(w.check().unwrap_err().to_string().contains("failed 2 calls in a row"));
    }
}
