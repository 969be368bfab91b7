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

/// `openai:<base-url>[,<base-url>...]#<model>[?ctx=<tokens>]`: one model
/// served by one endpoint or a pool of them (`pool`), with its context
/// window when the spec gives it (`context`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Endpoint {
    pub base_urls: Vec<String>,
    pub model: String,
    /// `?ctx=N`: the model's context window in tokens.
    pub ctx: Option<u32>,
}

impl Endpoint {
    /// Whether `spec` names an OpenAI-compatible endpoint.
    pub fn is_spec(spec: &str) -> bool {
        spec.starts_with("openai:")
    }

    pub fn parse(spec: &str) -> Result<Endpoint> {
        let usage = |m: &str| {
            Error::Usage(format!("{spec:?}: {m} (expected openai:<base-url>[,<base-url>...]#<model>[?ctx=<tokens>])"))
        };
        let rest = spec.strip_prefix("openai:").ok_or_else(|| usage("not an openai: spec"))?;
        let (urls, model) = rest.rsplit_once('#').ok_or_else(|| usage("no #<model>"))?;
        let (model, ctx) = match model.split_once('?') {
            None => (model, None),
            Some((model, query)) => {
                let n = query.strip_prefix("ctx=").ok_or_else(|| usage("the only option after ? is ctx=<tokens>"))?;
                match n.parse::<u32>() {
                    Ok(n) if n >= 64 => (model, Some(n)),
                    _ => return Err(usage("ctx= takes the context window in tokens, at least 64")),
                }
            }
        };
        if model.is_empty() {
            return Err(usage("empty model name"));
        }
        let mut base_urls: Vec<String> = Vec::new();
        for url in urls.split(',') {
            let authority = match url.strip_prefix("http://").or_else(|| url.strip_prefix("https://")) {
                Some(rest) => rest.split('/').next().unwrap_or(""),
                None => return Err(usage("each base URL must start with http:// or https://")),
            };
            if authority.is_empty() {
                return Err(usage("a base URL has no host"));
            }
            // The spec is logged in every model call: a key in it would be
            // too (and this error does not echo it).
            if authority.contains('@') {
                return Err(Error::Usage(format!(
                    "a model spec holds credentials in its URL (user:key@host): put the API key in {} instead",
                    API_KEY_ENV[0]
                )));
            }
            let url = url.trim_end_matches('/').to_string();
            if base_urls.contains(&url) {
                return Err(usage(&format!("{url} is listed twice")));
            }
            base_urls.push(url);
        }
        Ok(Endpoint { base_urls, model: model.to_string(), ctx })
    }

    pub fn is_https(&self) -> bool {
        self.base_urls.iter().any(|u| u.starts_with("https://"))
    }

    /// The chat-completions URL of base URL `i`.
    pub fn url(&self, i: usize) -> String {
        format!("{}/chat/completions", self.base_urls[i])
    }

    /// The spec back, as logged in `model`.
    pub fn name(&self) -> String {
        let ctx = self.ctx.map(|n| format!("?ctx={n}")).unwrap_or_default();
        format!("openai:{}#{}{ctx}", self.base_urls.join(","), self.model)
    }

    /// The model listing URL of base URL `i` (`/v1/models`).
    pub fn models_url(&self, i: usize) -> String {
        format!("{}/models", self.base_urls[i])
    }
}

/// Timeouts, retries and sampling settings, from the environment.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    pub timeout: Duration,
    pub retries: u32,
    pub backoff_ms: u64,
    pub temperature: f64,
    pub max_tokens: u32,
    /// Whether policy requests carry `tools` (the chat-completions tool API).
    pub tools: bool,
    /// Endpoint failures in a row that declare the endpoint down (0: never).
    /// Not in `run.json`: it shapes no committed data, so a run may be
    /// resumed with another bound.
    pub failures_max: u32,
    /// `MAGMA_CA_FILE`: extra roots for https. Not in `run.json` either.
    pub ca_file: Option<std::path::PathBuf>,
    /// Requests one endpoint holds at once (`pool::INFLIGHT_ENV`); shapes no
    /// data, so not in `run.json`.
    pub inflight_max: usize,
    /// Whether each endpoint's in-flight limit adapts below the cap
    /// (`pool::Limiter`; `pool::ADAPTIVE_ENV`); shapes no data either.
    pub adaptive: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            timeout: Duration::from_secs_f64(TIMEOUT_S_DEFAULT),
            retries: RETRIES_DEFAULT,
            backoff_ms: BACKOFF_MS_DEFAULT,
            temperature: TEMPERATURE_DEFAULT,
            max_tokens: MAX_TOKENS_DEFAULT,
            tools: true,
            failures_max: crate::health::FAILURES_MAX_DEFAULT,
            ca_file: None,
            inflight_max: crate::pool::CONCURRENCY_MAX,
            adaptive: true,
        }
    }
}

fn env_num<T: std::str::FromStr>(name: &str) -> Result<Option<T>> {
    match std::env::var(name) {
        Ok(v) if !v.trim().is_empty() => {
            v.trim().parse().map(Some).map_err(|_| Error::Usage(format!("{name}={v:?} is not a valid number")))
        }
        _ => Ok(None),
    }
}

impl Settings {
    pub fn from_env() -> Result<Settings> {
        let d = Settings::default();
        let timeout_s: f64 = env_num(TIMEOUT_ENV)?.unwrap_or(TIMEOUT_S_DEFAULT);
        if !(timeout_s > 0.0 && timeout_s <= 3600.0) {
            return Err(Error::Usage(format!("{TIMEOUT_ENV} must be in (0, 3600] seconds")));
        }
        let retries = env_num(RETRIES_ENV)?.unwrap_or(d.retries);
        if retries > RETRIES_MAX {
            return Err(Error::Usage(format!("{RETRIES_ENV} must be at most {RETRIES_MAX}")));
        }
        Ok(Settings {
            timeout: Duration::from_secs_f64(timeout_s),
            retries,
            backoff_ms: env_num::<u64>(BACKOFF_ENV)?.unwrap_or(d.backoff_ms).min(BACKOFF_MS_MAX),
            temperature: env_num(TEMPERATURE_ENV)?.unwrap_or(d.temperature),
            max_tokens: env_num(MAX_TOKENS_ENV)?.unwrap_or(d.max_tokens),
            tools: match std::env::var(TOOLS_ENV).as_deref().map(str::trim) {
                Err(_) | Ok("") | Ok("1") => true,
                Ok("0") => false,
                Ok(v) => return Err(Error::Usage(format!("{TOOLS_ENV}={v:?}: expected 0 or 1"))),
            },
            adaptive: match std::env::var(crate::pool::ADAPTIVE_ENV).as_deref().map(str::trim) {
                Err(_) | Ok("") | Ok("1") => true,
                Ok("0") => false,
                Ok(v) => return Err(Error::Usage(format!("{}={v:?}: expected 0 or 1", crate::pool::ADAPTIVE_ENV))),
            },
            failures_max: env_num(FAILURES_ENV)?.unwrap_or(d.failures_max),
            ca_file: std::env::var_os(CA_FILE_ENV).filter(|v| !v.is_empty()).map(Into::into),
            inflight_max: match env_num::<usize>(crate::pool::INFLIGHT_ENV)? {
                None => d.inflight_max,
                Some(n) if (1..=crate::pool::CONCURRENCY_MAX).contains(&n) => n,
                Some(_) => {
                    return Err(Error::Usage(format!(
                        "{} must be 1..={}",
                        crate::pool::INFLIGHT_ENV,
                        crate::pool::CONCURRENCY_MAX
                    )));
                }
            },
        })
    }

    /// What `run.json` records.
    pub fn to_json(&self) -> Value {
        json!({
            "timeout_s": self.timeout.as_secs_f64(),
            "retries": self.retries,
            "backoff_ms": self.backoff_ms,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
            "tools": self.tools,
        })
    }

    /// The wait before retry `attempt` (0-based): doubling from
    /// `backoff_ms` up to `BACKOFF_MS_MAX`, or what a 429's `Retry-After`
    /// asks if that is longer (up to `RETRY_AFTER_S_MAX`).
    pub fn backoff(&self, attempt: u32, retry_after_s: Option<u64>) -> Duration {
        let exp = self.backoff_ms.saturating_mul(1u64 << attempt.min(20)).min(BACKOFF_MS_MAX);
        let asked = retry_after_s.unwrap_or(0).min(RETRY_AFTER_S_MAX).saturating_mul(1000);
        Duration::from_millis(exp.max(asked))
    }
}

pub use crate::exchange::Exchange;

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

/// The PEM certificates of `path`, for a one-line error naming `what`.
fn pem_certs(path: &std::path::Path, what: &str) -> Result<Vec<ureq::tls::Certificate<'static>>> {
    let bad = |m: String| Error::Usage(format!("{what} {}: {m}", path.display()));
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let mut certs = Vec::new();
    for item in ureq::tls::parse_pem(&bytes) {
        if let ureq::tls::PemItem::Certificate(c) = item.map_err(|e| bad(format!("not PEM: {e}")))? {
            certs.push(c);
        }
    }
    if certs.is_empty() {
        return Err(bad("no certificate in it".into()));
    }
    Ok(certs)
}

/// The roots https trusts: the system's bundle (`SSL_CERT_FILE` or the
/// first of `SYSTEM_CA_FILES`), else the webpki roots; plus `ca_file`'s.
pub fn root_certs(ca_file: Option<&std::path::Path>) -> Result<Vec<ureq::tls::Certificate<'static>>> {
    let system = std::env::var_os("SSL_CERT_FILE")
        .filter(|v| !v.is_empty())
        .map(std::path::PathBuf::from)
        .or_else(|| SYSTEM_CA_FILES.iter().map(std::path::PathBuf::from).find(|p| p.is_file()));
    let mut certs = match system {
        Some(p) => pem_certs(&p, "the system CA bundle")?,
        None => webpki_root_certs::TLS_SERVER_ROOT_CERTS
            .iter()
            .map(|c| ureq::tls::Certificate::from_der(c.as_ref()).to_owned())
            .collect(),
    };
    if let Some(p) = ca_file {
        certs.extend(pem_certs(p, CA_FILE_ENV)?);
    }
    Ok(certs)
}

/// An agent for `settings`: ring as rustls's provider, `roots` trusted.
fn agent(settings: &Settings, roots: Option<Vec<ureq::tls::Certificate<'static>>>) -> ureq::Agent {
    let mut config = ureq::Agent::config_builder()
        .timeout_global(Some(settings.timeout))
        .timeout_connect(Some(settings.timeout.min(Duration::from_secs_f64(CONNECT_TIMEOUT_S_MAX))))
        .http_status_as_error(false)
        // Keep a connection per request in flight (the default keeps 3).
        .max_idle_connections_per_host(crate::pool::CONCURRENCY_MAX)
        .max_idle_connections(4 * crate::pool::CONCURRENCY_MAX);
    if let Some(roots) = roots {
        // Deprecated for its lack of post-quantum key exchange; aws-lc-rs
        // has it but needs cmake, which this machine lacks.
        #[allow(deprecated)]
        let ring = rustls::crypto::ring::default_provider();
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(std::sync::Arc::new(ring))
            .root_certs(ureq::tls::RootCerts::Specific(std::sync::Arc::new(roots)))
            .build();
        config = config.tls_config(tls);
    }
    config.build().into()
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

/// The policy sample a completion becomes: a tool-call reply, a text reply
/// (with or without `<tool_call>`), or a format failure.
pub fn sample_of(ex: Exchange, result: std::result::Result<Message, String>) -> Sample {
    let mut s = match result {
        Err(e) => Sample {
            raw: String::new(),
            action: Action::Malformed { raw: String::new() },
            parse_error: Some(e),
            latency_ms: 0.0,
            prompt_tokens: None,
            completion_tokens: None,
            exchange: None,
        },
        Ok(m) => {
            let text = strip_think(&m.content).trim().to_string();
            match m.tool_calls.as_slice() {
                [] => Sample::from_raw(text),
                [c] => match tool_call_from_json(c) {
                    Ok(call) => {
                        let action = Action::Turn { text, call: Some(call) };
                        // The text form a tokenizer sees for the same turn. A
                        // turn whose text or arguments hold the tags themselves
                        // has no faithful text form: a format failure (this was
                        // a debug assertion, which the fuzzer tripped).
                        let raw = render_raw(&action);
                        if parse_raw(&raw).as_ref() == Ok(&action) {
                            Sample { raw, action, parse_error: None, ..Sample::from_raw(String::new()) }
                        } else {
                            malformed(&m, "tool call: its <tool_call> text form is ambiguous".into())
                        }
                    }
                    Err(e) => malformed(&m, format!("tool call: {e}")),
                },
                many => malformed(&m, format!("{} tool calls; at most one is allowed", many.len())),
            }
        }
    };
    s.latency_ms = ex.latency_ms;
    s.prompt_tokens = ex.prompt_tokens;
    s.completion_tokens = ex.completion_tokens;
    let mut ex = ex;
    if ex.parse_error.is_none() {
        ex.parse_error = s.parse_error.clone();
    }
    s.exchange = Some(ex);
    s
}

fn malformed(m: &Message, why: String) -> Sample {
    let raw = serde_json::to_string(&json!({ "content": m.content, "tool_calls": m.tool_calls })).expect("json");
    Sample {
        action: Action::Malformed { raw: raw.clone() },
        raw,
        parse_error: Some(why),
        ..Sample::from_raw(String::new())
    }
}

/// `openai:<base-url>#<model>` as the rollout policy.
pub struct OpenAiPolicy {
    pub client: Client,
}

impl OpenAiPolicy {
    pub fn parse(spec: &str) -> Result<OpenAiPolicy> {
        Ok(OpenAiPolicy { client: Client::new(Endpoint::parse(spec)?, Settings::from_env()?)? })
    }

    /// The request body for one sample: the policy prompt as the system
    /// message, then the history the collector built.
    pub fn request(&self, req: &PolicyRequest<'_>, seed: u64) -> Value {
        self.request_of(req.tools, req.messages, seed)
    }

    /// The request body for one sample of `chat` (the history as sent,
    /// after `window.rs` fitted it).
    fn request_of(&self, tools: &[ToolSpec], chat: &[ChatMessage], seed: u64) -> Value {
        let schemas: Vec<Value> = tools.iter().map(ToolSpec::json_schema).collect();
        let vars = BTreeMap::from([("tools", serde_json::to_string(&schemas).expect("tools"))]);
        let system = Prompts::embedded().get("policy").render(&vars).system;
        let mut messages = vec![json!(ChatMessage::new("system", system))];
        let rest = match chat.first() {
            Some(m) if m.role == "system" => &chat[1..],
            _ => chat,
        };
        let tools = self.client.settings.tools;
        messages.extend(rest.iter().map(|m| if tools { json!(m) } else { json!(as_text(m)) }));
        let mut body = self.client.body(messages, seed);
        if tools {
            body["tools"] = json!(schemas);
            body["tool_choice"] = json!("auto");
        }
        body
    }
}

impl Policy for OpenAiPolicy {
    fn model(&self) -> String {
        self.client.endpoint.name()
    }

    fn health(&self) -> Option<&Health> {
        Some(self.client.health())
    }

    /// The `n` samples are `n` requests sent at once (each with its own
    /// seed), returned in sample order.
    fn sample(&self, req: &PolicyRequest<'_>, n: usize, seed: u64) -> Vec<Sample> {
        let one = |i: usize| {
            let seed = derive_seed(seed, "sample", i as u64);
            let build = |chat: &[ChatMessage]| self.request_of(req.tools, chat, seed);
            let (ex, result) = self.client.chat_in_window(req.messages, req.rates, &build);
            sample_of(ex, result)
        };
        if n <= 1 {
            return (0..n).map(one).collect();
        }
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..n).map(|i| s.spawn(move || one(i))).collect();
            handles.into_iter().map(|h| h.join().expect("a sampling thread panicked")).collect()
        })
    }
}

/// A history message without the tool API: an assistant tool call as its
/// `<tool_call>` text, tool feedback as a user turn.
fn as_text(m: &ChatMessage) -> ChatMessage {
    match m.role.as_str() {
        "assistant" if !m.tool_calls.is_empty() => {
            let calls: Vec<String> = m
                .tool_calls
                .iter()
                .map(|c| {
                    let args: Value = serde_json::from_str(&c.function.arguments).unwrap_or(Value::Null);
                    format!(
                        "<tool_call>\n{}\n</tool_call>",
                        canonical_json(&json!({"name": c.function.name, "arguments": args}))
                    )
                })
                .collect();
            let text =
                if m.content.is_empty() { calls.join("\n") } else { format!("{}\n{}", m.content, calls.join("\n")) };
            ChatMessage::new("assistant", text)
        }
        "tool" => ChatMessage::new("user", format!("Tool feedback: {}", m.content)),
        _ => m.clone(),
    }
}

/// `openai:<base-url>#<model>` as the coach: the diagnosis and correction
/// prompts.
pub struct OpenAiCoach {
    pub client: Client,
}

fn history_text(messages: &[ChatMessage]) -> String {
    let lines: Vec<String> = messages
        .iter()
        .filter(|m| m.role != "system")
        .map(|m| {
            let calls: Vec<String> =
                m.tool_calls.iter().map(|c| format!(" -> {}({})", c.function.name, c.function.arguments)).collect();
            format!("[{}] {}{}", m.role, m.content.replace('\n', " "), calls.join(""))
        })
        .collect();
    if lines.is_empty() { "(nothing)".into() } else { lines.join("\n") }
}

/// The coach's diagnosis answer for a subgoal of `steps` steps: the step
/// (`0..steps`) and the text.
pub fn parse_diagnosis(answer: &str, steps: usize) -> std::result::Result<(u32, String), String> {
    let v = json_object_in(strip_think(answer))?;
    let step = v.get("step").and_then(Value::as_u64).ok_or("no integer \"step\"")?;
    if step >= steps as u64 {
        return Err(format!("step {step} is outside the subgoal (0 to {})", steps.saturating_sub(1)));
    }
    let text = v.get("diagnosis").and_then(Value::as_str).unwrap_or("").to_string();
    Ok((step as u32, text))
}

/// The coach's correction answer: the proposals in the tool schema
/// (a recovery only if `recovery_allowed`), and why any was skipped.
pub fn parse_proposals(answer: &str, tools: &[ToolSpec], recovery_allowed: bool) -> (Vec<Proposal>, Vec<String>) {
    let v = match json_object_in(strip_think(answer)) {
        Ok(v) => v,
        Err(e) => return (Vec::new(), vec![e]),
    };
    let (mut out, mut notes) = (Vec::new(), Vec::new());
    for (key, kind) in [("correction", CandidateKind::Correction), ("recovery", CandidateKind::Recovery)] {
        if kind == CandidateKind::Recovery && !recovery_allowed {
            continue;
        }
        match coach_action(v.get(key).unwrap_or(&Value::Null), tools) {
            Ok(Some(action)) => out.push(Proposal { kind, action }),
            Ok(None) => {}
            Err(e) => notes.push(format!("{key} skipped: {e}")),
        }
    }
    (out, notes)
}

/// SimUser's answer: the instruction it wrote (a `<think>` block and
/// surrounding quotes dropped), or why there is none.
pub fn parse_instruction(answer: &str) -> std::result::Result<String, String> {
    // One pair of quotes around the whole answer goes (a quoted word at its
    // end stays: trimming every quote cut `"box"` to `"box`).
    let t = strip_think(answer).trim();
    let t = match t.strip_prefix('"').and_then(|u| u.strip_suffix('"')) {
        Some(inner) => inner.trim(),
        None => t,
    };
    if t.is_empty() { Err("empty instruction; the template's is kept".into()) } else { Ok(t.to_string()) }
}

/// An action the coach wrote, checked against the tool schema.
fn coach_action(v: &Value, tools: &[ToolSpec]) -> std::result::Result<Option<Action>, String> {
    let obj = match v {
        Value::Null => return Ok(None),
        Value::Object(o) => o,
        _ => return Err("not an object".into()),
    };
    let text = obj.get("text").and_then(Value::as_str).unwrap_or("").to_string();
    let call = match obj.get("tool_call") {
        None | Some(Value::Null) => None,
        Some(c) => {
            let call = tool_call_from_json(c)?;
            let tool = tools
                .iter()
                .find(|t| t.name == call.name)
                .ok_or_else(|| format!("tool {:?} is not in the tool schema", call.name))?;
            if let Some(k) = call.arguments.keys().find(|k| !tool.params.iter().any(|p| &p.name == *k)) {
                return Err(format!("tool {:?} has no argument {k:?}", call.name));
            }
            Some(call)
        }
    };
    Ok(Some(Action::Turn { text, call }))
}

/// The variables the diagnosis and repair prompts share: the failed stage,
/// its failure category and the privileged task.
fn failed_stage_vars(stage: &FailedStage<'_>) -> BTreeMap<&'static str, String> {
    let start = stage.start();
    let j = stage.verdict.stage as usize;
    let steps: Vec<String> = stage
        .steps
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let validity = if s.outcome.valid { "valid" } else { "invalid" };
            let class = s.outcome.error.map(|c| format!(", {}", c.name())).unwrap_or_default();
            format!("{i}: {} -> {} [{validity}{class}]", s.action.render(), s.feedback(FeedbackForm::TextFirst))
        })
        .collect();
    BTreeMap::from([
        ("instruction", start.world.spec().instruction(j)),
        ("failure_class", stage.failure_class().map_or("unknown", |c| c.name()).to_string()),
        (
            "verdict",
            if stage.verdict.detail.is_empty() { "the subgoal failed".into() } else { stage.verdict.detail.clone() },
        ),
        ("privileged", canonical_json(&start.world.latent())),
        ("steps", steps.join("\n")),
        ("step_max", (stage.steps.len() - 1).to_string()),
    ])
}

/// The diagnosis in a coach's answer, or the fallback to the step where the
/// failure showed (re-execution decides whether a proposal there helps),
/// noted as the exchange's parse error.
fn diagnosis_of(stage: &FailedStage<'_>, answer: std::result::Result<&str, String>, ex: &mut Exchange) -> Diagnosis {
    let n = stage.steps.len();
    match answer.and_then(|a| parse_diagnosis(a, n)) {
        Ok((step, text)) => Diagnosis { failure_class: stage.failure_class(), step, diagnosis: text },
        // Fallback: the step where the failure showed; re-execution decides
        // whether a proposal there helps.
        Err(e) => {
            ex.parse_error = Some(e.clone());
            Diagnosis {
                failure_class: stage.failure_class(),
                step: (n - 1) as u32,
                diagnosis: format!("(no usable diagnosis: {e}; defaulting to the last step)"),
            }
        }
    }
}

/// AutoTraj's repair answer: the corrected remainder in the tool schema,
/// up to its first unusable step, and why it stopped there.
pub fn parse_repair(answer: &str, tools: &[ToolSpec]) -> (Vec<Action>, Option<String>) {
    let v = match json_object_in(strip_think(answer)) {
        Ok(v) => v,
        Err(e) => return (Vec::new(), Some(e)),
    };
    let Some(steps) = v.get("trajectory").and_then(Value::as_array) else {
        return (Vec::new(), Some("no \"trajectory\"".into()));
    };
    let mut actions = Vec::new();
    for (i, a) in steps.iter().enumerate() {
        match coach_action(a, tools) {
            Ok(Some(action)) => actions.push(action),
            Ok(None) => break,
            Err(e) => return (actions, Some(format!("trajectory step {i} skipped and the rest with it: {e}"))),
        }
    }
    if steps.is_empty() {
        return (actions, Some("an empty \"trajectory\"".into()));
    }
    (actions, None)
}

impl OpenAiCoach {
    pub fn parse(spec: &str) -> Result<OpenAiCoach> {
        Ok(OpenAiCoach { client: Client::new(Endpoint::parse(spec)?, Settings::from_env()?)? })
    }

    /// Asks with `template`, its variables from `vars` and, when the
    /// template shows the policy's chat (`history`), the chat as fitted to
    /// the window (`window.rs`).
    fn ask(
        &self,
        stage: &FailedStage<'_>,
        template: &str,
        vars: &BTreeMap<&str, String>,
        history: Option<&[ChatMessage]>,
        seed: u64,
    ) -> (Exchange, std::result::Result<String, String>) {
        let build = |chat: &[ChatMessage]| {
            let mut vars = vars.clone();
            if history.is_some() {
                vars.insert("history", history_text(chat));
            }
            let r = Prompts::embedded().get(template).render(&vars);
            let mut messages = vec![json!(ChatMessage::new("system", r.system))];
            messages.extend(r.user.map(|u| json!(ChatMessage::new("user", u))));
            self.client.body(messages, seed)
        };
        let (ex, result) = self.client.chat_in_window(history.unwrap_or(&[]), &stage.rates, &build);
        (ex, result.map(|m| m.content))
    }
}

impl Coach for OpenAiCoach {
    fn model(&self) -> String {
        self.client.endpoint.name()
    }

    fn health(&self) -> Option<&Health> {
        Some(self.client.health())
    }

    fn diagnose(&self, stage: &FailedStage<'_>, seed: u64) -> Diagnosis {
        self.diagnose_logged(stage, seed).0
    }

    fn propose(&self, stage: &FailedStage<'_>, diagnosis: &Diagnosis, seed: u64) -> Vec<Proposal> {
        self.propose_logged(stage, diagnosis, seed).0
    }

    fn diagnose_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Diagnosis, Option<Exchange>) {
        let vars = failed_stage_vars(stage);
        let (mut ex, answer) = self.ask(stage, "coach_diagnosis", &vars, None, derive_seed(seed, "diagnosis", 0));
        let diagnosis = diagnosis_of(stage, answer.as_deref().map_err(Clone::clone), &mut ex);
        (diagnosis, Some(ex))
    }

    fn repair(&self, stage: &FailedStage<'_>, seed: u64) -> Repair {
        self.repair_logged(stage, seed).0
    }

    /// One call: the diagnosis and the corrected remainder. An unusable
    /// diagnosis falls back to the last step; actions outside the tool
    /// schema end the remainder there (the parse error says where).
    fn repair_logged(&self, stage: &FailedStage<'_>, seed: u64) -> (Repair, Option<Exchange>) {
        let mut vars = failed_stage_vars(stage);
        let schemas: Vec<Value> = stage.tools.iter().map(ToolSpec::json_schema).collect();
        vars.insert("tools", serde_json::to_string(&schemas).expect("tools"));
        let (mut ex, answer) = self.ask(stage, "coach_repair", &vars, None, derive_seed(seed, "repair", 0));
        let diagnosis = diagnosis_of(stage, answer.as_deref().map_err(Clone::clone), &mut ex);
        let (actions, note) = match &answer {
            Ok(a) => parse_repair(a, stage.tools),
            Err(_) => (Vec::new(), None),
        };
        if let Some(note) = note {
            ex.parse_error = Some(ex.parse_error.take().map_or(note.clone(), |p| format!("{p}; {note}")));
        }
        (Repair { diagnosis, actions }, Some(ex))
    }

    fn propose_logged(
        &self,
        stage: &FailedStage<'_>,
        diagnosis: &Diagnosis,
        seed: u64,
    ) -> (Vec<Proposal>, Option<Exchange>) {
        let l = (diagnosis.step as usize).min(stage.steps.len() - 1);
        let s = &stage.steps[l];
        let j = stage.verdict.stage as usize;
        let recovery_allowed = s.executed_and_failed() && s.outcome.closed.is_none();
        let schemas: Vec<Value> = stage.tools.iter().map(ToolSpec::json_schema).collect();
        let vars = BTreeMap::from([
            ("instruction", stage.start().world.spec().instruction(j)),
            ("privileged", canonical_json(&s.parent.world.latent())),
            ("diagnosis", diagnosis.diagnosis.clone()),
            ("step", l.to_string()),
            ("action", s.action.render()),
            ("feedback", s.feedback(FeedbackForm::TextFirst)),
            ("tools", serde_json::to_string(&schemas).expect("tools")),
            (
                "recovery",
                if recovery_allowed {
                    "Its execution failed, so also propose a \"recovery\": the action to take right after it, from the \
                     state it left."
                        .into()
                } else {
                    "Set \"recovery\" to null.".to_string()
                },
            ),
        ]);
        let (mut ex, answer) =
            self.ask(stage, "coach_correction", &vars, Some(&s.parent.messages), derive_seed(seed, "correction", 0));
        let (out, notes) = match answer {
            Err(e) => (Vec::new(), vec![e]),
            Ok(a) => parse_proposals(&a, stage.tools, recovery_allowed),
        };
        if !notes.is_empty() {
            ex.parse_error = Some(notes.join("; "));
        }
        (out, Some(ex))
    }
}

/// `openai:<base-url>#<model>` as SimUser: rewrites each stage's instruction.
pub struct OpenAiSimUser {
    pub client: Client,
}

impl OpenAiSimUser {
    pub fn parse(spec: &str) -> Result<OpenAiSimUser> {
        Ok(OpenAiSimUser { client: Client::new(Endpoint::parse(spec)?, Settings::from_env()?)? })
    }
}

impl SimUser for OpenAiSimUser {
    fn model(&self) -> String {
        self.client.endpoint.name()
    }

    fn health(&self) -> Option<&Health> {
        Some(self.client.health())
    }

    fn realize(&self, req: &SimUserRequest<'_>, seed: u64) -> Realized {
        let dialogue = if req.earlier.is_empty() {
            "(none)".to_string()
        } else {
            req.earlier.iter().map(|s| format!("- {s}")).collect::<Vec<_>>().join("\n")
        };
        let vars = BTreeMap::from([
            ("instruction", req.instruction.to_string()),
            ("latent", canonical_json(req.latent)),
            ("dialogue", dialogue),
        ]);
        let r = Prompts::embedded().get("simuser").render(&vars);
        let mut messages = vec![json!(ChatMessage::new("system", r.system))];
        messages.extend(r.user.map(|u| json!(ChatMessage::new("user", u))));
        let (mut ex, result) = self.client.chat(self.client.body(messages, seed));
        let text = match result.map(|m| parse_instruction(&m.content)) {
            Ok(Ok(t)) => Some(t),
            Ok(Err(e)) => {
                ex.parse_error = Some(e);
                None
            }
            Err(_) => None,
        };
        Realized { text, exchange: Some(ex) }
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
