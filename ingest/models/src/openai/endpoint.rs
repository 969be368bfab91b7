//! A served model's spec (`Endpoint`: `openai:<url>[,<url>...]#<model>[?ctx=N]`)
//! and the client's settings from `MAGMA_OPENAI_*` (`Settings`).

use super::*;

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

pub(super) fn env_num<T: std::str::FromStr>(name: &str) -> Result<Option<T>> {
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
