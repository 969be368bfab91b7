//! Real models behind an OpenAI-compatible chat-completions server (vLLM,
//! Ollama, llama.cpp's server, ...): `openai:<base-url>#<model>` as the
//! policy, the coach and SimUser.
//!
//! The policy gets the task's randomized tools as `tools` and answers with
//! `tool_calls`, or with the plain-text `<tool_call>{...}</tool_call>` form
//! Qwen-style templates emit (parsed by `chat::parse_raw`). The coach and
//! SimUser get the paper's prompts (`data/prompts/`) and answer with JSON or
//! text.
//!
//! Robustness: one timeout per attempt, up to `retries` retries with
//! exponential backoff on transport errors (timeouts included), 429 and 5xx;
//! any other status is final. A timeout once connected is a slow server
//! (`attempt_timed_out`): its retry never goes back to that endpoint while
//! it may still be working on the request (`pool::Outcome::TimedOut`). A call that still has no usable answer, or an
//! answer that does not parse, is logged whole and becomes a format failure
//! of the policy (a fallback diagnosis or a skipped proposal for the coach,
//! the template instruction for SimUser). A dead endpoint is not data: each
//! client's `Health` counts endpoint failures in a row (`health`), and at
//! `failures_max` the endpoint is down, its later calls are not sent and the
//! campaign stops. Every
//! call's `Exchange` (the request body, every attempt, the final raw body,
//! wall-clock latency, token counts) goes into its model-call event. The API
//! key goes into the `Authorization` header only, never into an exchange,
//! and a URL with credentials in it is refused.
//!
//! Transport: `http://` or `https://` (rustls with the ring provider). https
//! trusts the system's CA bundle (`SSL_CERT_FILE` or `SYSTEM_CA_FILES`; the
//! compiled-in webpki roots where there is none) plus the certificates of
//! `MAGMA_CA_FILE`, for a private CA.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use magma_replay::rng::derive_seed;
use magma_schemas::chat::{ChatMessage, parse_raw, render_raw, tool_call_from_json};
use magma_schemas::events::CandidateKind;
use magma_schemas::{Action, ToolSpec, canonical_json};
use serde_json::{Value, json};

use crate::coach::{Coach, Diagnosis, FailedStage, FeedbackForm, Proposal, Repair};
use crate::error::{Error, Result};
use crate::health::Health;
use crate::policy::{Policy, PolicyRequest, Sample};
use crate::pool::{GhostRef, Outcome as PoolOutcome, Pool};
use crate::prompts::Prompts;
use crate::simuser::{Realized, SimUser, SimUserRequest};

mod coach;
mod endpoint;
mod policy;
mod simuser;
mod tls;

pub use coach::{OpenAiCoach, parse_diagnosis, parse_proposals, parse_repair};
pub use endpoint::{Endpoint, Settings};
pub use policy::{OpenAiPolicy, sample_of};
pub use simuser::{OpenAiSimUser, parse_instruction};
use tls::agent;

/// The environment variables the API key is read from, first set one wins.
pub const API_KEY_ENV: &[&str] = &["MAGMA_API_KEY", "OPENAI_API_KEY"];
/// Seconds one attempt may take (connect, send, wait, read).
pub const TIMEOUT_ENV: &str = "MAGMA_OPENAI_TIMEOUT_S";
/// Retries after the first attempt.
pub const RETRIES_ENV: &str = "MAGMA_OPENAI_RETRIES";
/// The first backoff; it doubles per retry up to `BACKOFF_MS_MAX`.
pub const BACKOFF_ENV: &str = "MAGMA_OPENAI_BACKOFF_MS";
pub const TEMPERATURE_ENV: &str = "MAGMA_OPENAI_TEMPERATURE";
pub const MAX_TOKENS_ENV: &str = "MAGMA_OPENAI_MAX_TOKENS";
/// Endpoint failures in a row (transport errors, timeouts, 429 or 5xx
/// after every retry, 401/403/404) after which the campaign stops; `0`: no
/// bound, every failure is data.
pub const FAILURES_ENV: &str = "MAGMA_OPENAI_FAILURES_MAX";
/// A PEM file of root certificates https trusts besides the default ones
/// (a private CA in front of a self-hosted server).
pub const CA_FILE_ENV: &str = "MAGMA_CA_FILE";
/// The system's CA bundle, first found: `SSL_CERT_FILE`, then these (Debian
/// and Ubuntu, Fedora and RHEL, Alpine and macOS). With none, https trusts
/// the webpki roots (Mozilla's list, compiled in).
pub const SYSTEM_CA_FILES: &[&str] =
    &["/etc/ssl/certs/ca-certificates.crt", "/etc/pki/tls/certs/ca-bundle.crt", "/etc/ssl/cert.pem"];
/// `0`: send no `tools` and render the history as plain text (tool calls as
/// `<tool_call>` text, tool feedback as user turns), for servers without
/// tool calling; the system prompt lists the tools either way.
pub const TOOLS_ENV: &str = "MAGMA_OPENAI_TOOLS";

pub const TIMEOUT_S_DEFAULT: f64 = 120.0;
pub const RETRIES_DEFAULT: u32 = 4;
pub const RETRIES_MAX: u32 = 16;
pub const BACKOFF_MS_DEFAULT: u64 = 500;
pub const BACKOFF_MS_MAX: u64 = 30_000;
/// The longest `Retry-After` honoured; a longer one waits this long.
pub const RETRY_AFTER_S_MAX: u64 = 600;
pub const TEMPERATURE_DEFAULT: f64 = 0.7;
pub const MAX_TOKENS_DEFAULT: u32 = 512;
/// Largest response body read; a longer one is a transport error.
pub const RESPONSE_BYTES_MAX: u64 = 8 << 20;
/// The longest a connection may take to open (or the attempt's timeout, if
/// shorter). A server that cannot be reached in that time is dead for the
/// attempt; one that took the connection and then gave no answer within
/// the timeout is slow (`attempt_timed_out`).
pub const CONNECT_TIMEOUT_S_MAX: f64 = 10.0;

pub use crate::exchange::Exchange;

pub use tls::root_certs;

/// The assistant message of a successful completion.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    pub content: String,
    /// `{"name", "arguments"}` of each `tool_calls` entry.
    pub tool_calls: Vec<Value>,
}

/// A chat-completions client for one endpoint.
pub struct Client {
    pub endpoint: Endpoint,
    pub settings: Settings,
    agent: ureq::Agent,
    key: Option<String>,
    health: Health,
    pool: Pool,
    /// The model's context window: the spec's `?ctx=`, else what the
    /// server's `/v1/models` said, asked once (`window.rs`).
    pub(crate) window: std::sync::OnceLock<Option<u32>>,
}

impl Client {
    /// A client with the API key from `API_KEY_ENV`.
    pub fn new(endpoint: Endpoint, settings: Settings) -> Result<Client> {
        let key = API_KEY_ENV.iter().find_map(|v| std::env::var(v).ok().filter(|k| !k.is_empty()));
        Client::with_key(endpoint, settings, key)
    }

    /// Fails only on an https endpoint whose roots cannot be read.
    pub fn with_key(endpoint: Endpoint, settings: Settings, key: Option<String>) -> Result<Client> {
        let roots = if endpoint.is_https() { Some(root_certs(settings.ca_file.as_deref())?) } else { None };
        let agent = agent(&settings, roots);
        let health = Health::new(&endpoint.name(), settings.failures_max);
        let pool = Pool::new(endpoint.base_urls.clone(), settings.inflight_max, settings.adaptive);
        let window = std::sync::OnceLock::new();
        if let Some(n) = endpoint.ctx {
            let _ = window.set(Some(n));
        }
        Ok(Client { endpoint, settings, agent, key, health, pool, window })
    }

    /// The endpoints and their state.
    pub fn pool(&self) -> &Pool {
        &self.pool
    }

    /// Whether the endpoint is up (endpoint failures in a row).
    pub fn health(&self) -> &Health {
        &self.health
    }

    /// POSTs `body` to `/chat/completions` with retries; never fails: the
    /// outcome is in the exchange and the result. Once the endpoint is down
    /// nothing is sent and the result says so.
    ///
    /// Each attempt holds a campaign permit (`pool::scheduler`) and a lease
    /// on the pool's least busy endpoint that is in. A call has `1 +
    /// retries` attempts per endpoint of its pool, so one dead endpoint of
    /// two costs no answer.
    pub fn chat(&self, body: Value) -> (Exchange, std::result::Result<Message, String>) {
        if let Some(why) = self.health.down() {
            let e = format!("not sent: {why}");
            let ex = Exchange {
                request: json!({ "url": self.endpoint.url(0), "body": body, "attempts": [] }),
                response: String::new(),
                parse_error: Some(e.clone()),
                latency_ms: 0.0,
                prompt_tokens: None,
                completion_tokens: None,
            };
            return (ex, Err(e));
        }
        let text = serde_json::to_string(&body).expect("request serializes");
        let sched = crate::pool::scheduler();
        let traffic = &sched.traffic;
        let t0 = Instant::now();
        let mut attempts = Vec::new();
        let mut last_body = String::new();
        let mut url = self.endpoint.url(0);
        let mut outcome: std::result::Result<String, String> = Err("no attempt".into());
        // Whether the last attempt failed at the endpoint (`health`).
        let mut endpoint_failed = false;
        let mut avoid = None;
        // The call's last attempt, if it timed out at a slow endpoint: the
        // retry does not go back there while that endpoint may still be
        // working on it.
        let mut ghost = None;
        let max_attempts = (self.settings.retries as usize + 1) * self.pool.len();
        for attempt in 0..max_attempts {
            if attempt > 0 {
                traffic.retries.fetch_add(1, Ordering::Relaxed);
            }
            let _permit = sched.permit();
            let lease = {
                // Waiting for an endpoint below its limit is waiting, not
                // in flight.
                traffic.in_flight.fetch_sub(1, Ordering::SeqCst);
                traffic.waiting.fetch_add(1, Ordering::SeqCst);
                let l = self.pool.acquire(avoid, ghost);
                traffic.waiting.fetch_sub(1, Ordering::SeqCst);
                traffic.in_flight.fetch_add(1, Ordering::SeqCst);
                l
            };
            let member = lease.index;
            url = self.endpoint.url(member);
            let ta = Instant::now();
            let mut req = self.agent.post(&url).header("Content-Type", "application/json");
            if let Some(k) = &self.key {
                req = req.header("Authorization", &format!("Bearer {k}"));
            }
            let (status, got, retry_after, retryable, slow) = match req.send(&text) {
                Err(e) => (None, Err(format!("transport: {e}")), None, true, attempt_timed_out(&e)),
                Ok(mut resp) => {
                    let status = resp.status().as_u16();
                    let retry_after = resp
                        .headers()
                        .get("retry-after")
                        .and_then(|v| v.to_str().ok())
                        .and_then(|v| v.trim().parse::<u64>().ok());
                    match resp.body_mut().with_config().limit(RESPONSE_BYTES_MAX).read_to_string() {
                        Err(e) => (
                            Some(status),
                            Err(format!("transport: reading the body: {e}")),
                            None,
                            true,
                            attempt_timed_out(&e),
                        ),
                        Ok(b) => {
                            let retryable = status == 429 || status >= 500;
                            (Some(status), Ok(b), retry_after, retryable, false)
                        }
                    }
                }
            };
            let latency_ms = ta.elapsed().as_secs_f64() * 1000.0;
            let mut a = json!({
                "attempt": attempt,
                "endpoint": self.endpoint.base_urls[member],
                "status": status,
                "latency_ms": latency_ms,
            });
            match &got {
                Ok(b) => {
                    a["body"] = json!(b);
                    last_body = b.clone();
                }
                Err(e) => a["error"] = json!(e),
            }
            attempts.push(a);
            endpoint_failed = match (status, &got) {
                (_, Err(_)) => true,
                (Some(s), Ok(_)) => endpoint_failure(s),
                (None, Ok(_)) => false,
            };
            ghost = None;
            if endpoint_failed {
                traffic.failures.fetch_add(1, Ordering::Relaxed);
                if status == Some(429) {
                    traffic.throttled.fetch_add(1, Ordering::Relaxed);
                }
                if slow {
                    // Slow, not dead: the server took the request and may
                    // still be working on it. Its limit goes down and the
                    // request stays its ghost; the retry waits it out (or
                    // goes to another endpoint).
                    ghost = Some(GhostRef { index: member, seq: lease.seq });
                    lease.finish(PoolOutcome::TimedOut { ghost: self.settings.timeout });
                } else {
                    // One endpoint: the call's own doubling, as without a
                    // pool. Several: the endpoint's failures in a row, so a
                    // dead one is tried less and less often while the
                    // others serve.
                    let exponent = if self.pool.len() == 1 { attempt as u32 } else { self.pool.failures(member) };
                    let out = self.settings.backoff(exponent, retry_after);
                    lease.finish(PoolOutcome::Failed { out, loss: status == Some(429) });
                }
                avoid = Some(member);
            } else {
                traffic.answered.fetch_add(1, Ordering::Relaxed);
                lease.finish(PoolOutcome::Answered);
            }
            outcome = match (status, got) {
                (Some(s), Ok(b)) if (200..300).contains(&s) => Ok(b),
                (Some(s), Ok(b)) => Err(format!("http status {s}: {}", first_line(&b))),
                (None, Ok(_)) => unreachable!("a body always comes with a status"),
                (_, Err(e)) => Err(e),
            };
            if outcome.is_ok() || !retryable {
                break;
            }
        }
        let latency_ms = t0.elapsed().as_secs_f64() * 1000.0;
        let tries = attempts.len();
        let request = json!({ "url": url, "body": body, "attempts": attempts });
        let mut ex = Exchange {
            request,
            response: last_body,
            parse_error: None,
            latency_ms,
            prompt_tokens: None,
            completion_tokens: None,
        };
        let result = match outcome {
            Err(e) => Err(format!("{e} (after {tries} attempt(s))")),
            Ok(b) => parse_completion(&b, &mut ex),
        };
        self.health.record(match (&result, endpoint_failed) {
            (Err(e), true) => Some(e.as_str()),
            _ => None,
        });
        if let Err(e) = &result {
            ex.parse_error = Some(e.clone());
        }
        (ex, result)
    }

    /// The agent and the `Authorization` header, for `window.rs`.
    pub(crate) fn get(&self, url: &str) -> ureq::RequestBuilder<ureq::typestate::WithoutBody> {
        let mut req = self.agent.get(url);
        if let Some(k) = &self.key {
            req = req.header("Authorization", &format!("Bearer {k}"));
        }
        req
    }

    /// The common fields of every request body.
    pub(crate) fn body(&self, messages: Vec<Value>, seed: u64) -> Value {
        json!({
            "model": self.endpoint.model,
            "messages": messages,
            "temperature": self.settings.temperature,
            "max_tokens": self.settings.max_tokens,
            // Servers take a signed 32- or 64-bit seed; 31 bits fit all.
            "seed": seed & 0x7fff_ffff,
        })
    }
}

/// Whether a transport error is a timeout after the connection was made
/// (sending, waiting for or reading the answer): the server is slow, and
/// may still be working on the request. A refused or reset connection, a
/// name that does not resolve or a connection that took longer than
/// `CONNECT_TIMEOUT_S_MAX` to open is a dead endpoint instead.
pub fn attempt_timed_out(e: &ureq::Error) -> bool {
    use ureq::Timeout as T;
    match e {
        ureq::Error::Timeout(T::Connect | T::Resolve) => false,
        ureq::Error::Timeout(_) => true,
        ureq::Error::Io(io) => matches!(io.kind(), std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock),
        _ => false,
    }
}

/// A final status that says the endpoint, not the request, is the
/// problem: overloaded or failing (429, 5xx, after every retry), or the
/// wrong key, URL or model (401, 403, 404). Any other status (400 for a
/// context that is too long, 422, ...) is an answer about this request.
pub fn endpoint_failure(status: u16) -> bool {
    matches!(status, 401 | 403 | 404 | 429) || status >= 500
}

fn first_line(s: &str) -> String {
    let l = s.lines().next().unwrap_or("");
    if l.len() > 200 { format!("{}...", &l[..l.floor_char_boundary(200)]) } else { l.to_string() }
}

/// Reads `choices[0].message` and `usage` from a 2xx body.
pub fn parse_completion(body: &str, ex: &mut Exchange) -> std::result::Result<Message, String> {
    let v: Value = serde_json::from_str(body).map_err(|e| format!("response is not JSON: {e}"))?;
    // A count past u32 is not a count (it was truncated before: 2^32 became 0).
    let usage = |k: &str| v.pointer(&format!("/usage/{k}")).and_then(Value::as_u64).and_then(|n| u32::try_from(n).ok());
    ex.prompt_tokens = usage("prompt_tokens");
    ex.completion_tokens = usage("completion_tokens");
    let m = v.pointer("/choices/0/message").ok_or("response has no choices[0].message")?;
    let content = match m.get("content") {
        None | Some(Value::Null) => String::new(),
        Some(Value::String(s)) => s.clone(),
        Some(_) => return Err("choices[0].message.content is not a string".into()),
    };
    let mut tool_calls = Vec::new();
    for c in m.get("tool_calls").and_then(Value::as_array).into_iter().flatten() {
        let f = c.get("function").ok_or("a tool_calls entry has no function")?;
        tool_calls.push(json!({ "name": f.get("name"), "arguments": f.get("arguments") }));
    }
    Ok(Message { content, tool_calls })
}

/// Drops a leading `<think>...</think>` block (Qwen3 reasoning).
pub fn strip_think(s: &str) -> &str {
    let t = s.trim_start();
    match (t.strip_prefix("<think>"), t.find("</think>")) {
        (Some(_), Some(end)) => t[end + "</think>".len()..].trim_start(),
        _ => s,
    }
}

/// The first `{` to the last `}` of `text`, parsed.
pub fn json_object_in(text: &str) -> std::result::Result<Value, String> {
    let (Some(a), Some(b)) = (text.find('{'), text.rfind('}')) else {
        return Err("no JSON object in the answer".into());
    };
    if b < a {
        return Err("no JSON object in the answer".into());
    }
    match serde_json::from_str::<Value>(&text[a..=b]) {
        Ok(v @ Value::Object(_)) => Ok(v),
        Ok(_) => Err("the answer is not a JSON object".into()),
        Err(e) => Err(format!("the answer's JSON does not parse: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_parse() {
        let e = Endpoint::parse("openai:http://127.0.0.1:8000/v1/#qwen3-4b").unwrap();
        assert_eq!(e.url(0), "http://127.0.0.1:8000/v1/chat/completions");
        let p = Endpoint::parse("openai:http://a:8000/v1,https://b/v1/#Qwen/Qwen3-4B").unwrap();
        assert_eq!(p.base_urls, ["http://a:8000/v1", "https://b/v1"]);
        assert_eq!(
            (p.model.as_str(), p.name()),
            ("Qwen/Qwen3-4B", "openai:http://a:8000/v1,https://b/v1#Qwen/Qwen3-4B".into())
        );
        assert!(Endpoint::parse("openai:http://a/v1,http://a/v1#m").unwrap_err().to_string().contains("listed twice"));
        assert!(Endpoint::parse("openai:http://a/v1,#m").is_err());
        assert_eq!(e.name(), "openai:http://127.0.0.1:8000/v1#qwen3-4b");
        // A model name may itself hold '#'-free tags like ':'.
        assert_eq!(Endpoint::parse("openai:http://h:11434/v1#qwen3:4b").unwrap().model, "qwen3:4b");
        assert!(Endpoint::parse("openai:https://api.example/v1#m").unwrap().is_https());
        for bad in ["openai:http://h/v1", "openai:http://h/v1#", "openai:ftp://h#m", "openai:https://#m", "x"] {
            assert!(Endpoint::parse(bad).is_err(), "{bad}");
        }
        let e = Endpoint::parse("openai:https://u:sk-secret@h/v1#m").unwrap_err().to_string();
        assert!(e.contains("credentials in its URL") && !e.contains("sk-secret"), "{e}");
    }

    #[test]
    fn backoff_doubles_honours_retry_after_and_is_bounded() {
        let s = Settings { backoff_ms: 100, ..Settings::default() };
        let ms: Vec<u128> = (0..4).map(|a| s.backoff(a, None).as_millis()).collect();
        assert_eq!(ms, [100, 200, 400, 800]);
        assert_eq!(s.backoff(0, Some(2)).as_millis(), 2000);
        assert_eq!(s.backoff(30, None).as_millis(), BACKOFF_MS_MAX as u128);
    }

    #[test]
    fn think_blocks_and_json_in_text() {
        assert_eq!(strip_think("<think>hmm {x}</think>\n{\"step\": 1}"), "{\"step\": 1}");
        assert_eq!(json_object_in("Sure: {\"step\": 2, \"diagnosis\": \"x\"} ok").unwrap()["step"], 2);
        assert!(json_object_in("no json").is_err());
        assert!(json_object_in("{broken").is_err());
    }
}
