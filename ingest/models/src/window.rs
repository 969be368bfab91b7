//! A served model's requests kept inside its context window: the client's
//! side of `context` (the window asked of the server once, a chat fitted
//! to it, a refusal for length answered with one refitted request).

use std::time::Duration;

use magma_schemas::chat::ChatMessage;
use serde_json::{Value, json};

use crate::context::{Rates, budget, estimate, fit, overflow, window_in_models};
use crate::openai::{Client, Exchange, Message};

/// How long the one `/v1/models` question may take.
pub const MODELS_TIMEOUT: Duration = Duration::from_secs(10);

/// A refitted request asks for this share of what the refusal measured,
/// as the server counts no two prompts of one size alike.
const REFIT_SLACK: f64 = 0.95;

impl Client {
    /// The model's context window: the spec's `?ctx=`, else the first
    /// answer of a base URL's `/v1/models` that names it; `None` when no
    /// server says (the prompt then goes whole, and a refusal for length
    /// that names the window is refitted).
    pub fn window(&self) -> Option<u32> {
        *self.window.get_or_init(|| {
            (0..self.endpoint.base_urls.len()).find_map(|i| {
                let url = self.endpoint.models_url(i);
                let mut resp = self.get(&url).config().timeout_global(Some(MODELS_TIMEOUT)).build().call().ok()?;
                if resp.status().as_u16() != 200 {
                    return None;
                }
                let body = resp.body_mut().with_config().limit(1 << 20).read_to_string().ok()?;
                window_in_models(&body, &self.endpoint.model)
            })
        })
    }

    /// Sends the request `build` makes of `chat`, shortened by the rule of
    /// `context::fit` when its estimate is over the window's budget (at
    /// `rates`' bytes per token for this model), and logs in
    /// `request.context` the window, the budget, the estimate and what was
    /// left out. Without a known window the request goes as it is.
    pub fn chat_in_window(
        &self,
        chat: &[ChatMessage],
        rates: &Rates,
        build: &dyn Fn(&[ChatMessage]) -> Value,
    ) -> (Exchange, Result<Message, String>) {
        let bytes_per_token = rates.bytes_per_token(&self.endpoint.name());
        let window = self.window().or_else(|| rates.window(&self.endpoint.name()));
        let (body, mut context) = match window {
            Some(w) => self.fitted(chat, w, bytes_per_token, build),
            None => (build(chat), Value::Null),
        };
        let sent = body_bytes(&body);
        let (mut ex, result) = self.chat(body);
        let Some(refusal) = refused_for_length(&ex) else {
            if !context.is_null() {
                ex.request["context"] = context;
            }
            return (ex, result);
        };
        // The server counted the prompt: fit again at the bytes per token
        // that count implies (or at the window it named), once.
        let measured = refusal.prompt_tokens.map(|t| sent as f64 / f64::from(t.max(1)) * REFIT_SLACK);
        let Some(w) = refusal.window.or(window) else {
            return (ex, result);
        };
        let bpt = measured.map_or(bytes_per_token, |m| m.min(bytes_per_token));
        let (body, mut again) = self.fitted(chat, w, bpt, build);
        if body_bytes(&body) >= sent {
            // Nothing more to leave out: the refusal stands.
            if !context.is_null() {
                ex.request["context"] = context;
            }
            return (ex, result);
        }
        if context.is_null() {
            context = json!({});
        }
        again["refused"] = json!({
            "prompt_tokens": refusal.prompt_tokens,
            "window": refusal.window,
            "context": context,
            "attempts": ex.request["attempts"].take(),
        });
        let (mut ex, result) = self.chat(body);
        ex.request["context"] = again;
        (ex, result)
    }

    /// The request `build` makes of `chat` fitted to `window` at
    /// `bytes_per_token`, and its `context` record.
    fn fitted(
        &self,
        chat: &[ChatMessage],
        window: u32,
        bytes_per_token: f64,
        build: &dyn Fn(&[ChatMessage]) -> Value,
    ) -> (Value, Value) {
        let budget = budget(window, self.settings.max_tokens);
        let s = fit(chat, |m| estimate(body_bytes(&build(m)), bytes_per_token) <= budget);
        let sent = s.apply(chat).unwrap_or_else(|_| chat.to_vec());
        let body = build(&sent);
        let estimate = estimate(body_bytes(&body), bytes_per_token);
        let mut context = json!({
            "window": window,
            "max_tokens": self.settings.max_tokens,
            "budget": budget,
            "bytes_per_token": bytes_per_token,
            "estimate": estimate,
            "fits": estimate <= budget,
        });
        if !s.is_empty() {
            context["shortening"] = json!(s);
        }
        (body, context)
    }
}

/// The bytes of a request body as `Client::chat` sends it.
pub fn body_bytes(body: &Value) -> usize {
    serde_json::to_string(body).map_or(0, |t| t.len())
}

/// What a logged call of `model` teaches the task's `rates`: the request
/// body's bytes against the prompt tokens the server counted, and the
/// window a refusal named.
pub fn learn(rates: &mut Rates, model: &str, ex: &Exchange) {
    if let (Some(body), Some(tokens)) = (ex.request.get("body"), ex.prompt_tokens) {
        rates.observe(model, body_bytes(body), tokens);
    }
    let named = ex.request.pointer("/context/refused/window").and_then(Value::as_u64);
    if let Some(w) = named.and_then(|w| u32::try_from(w).ok()) {
        rates.learn_window(model, w);
    }
}

/// The final attempt's refusal for length, if that is how the call ended.
fn refused_for_length(ex: &Exchange) -> Option<crate::context::Overflow> {
    let last = ex.request.get("attempts")?.as_array()?.last()?;
    let status = u16::try_from(last.get("status")?.as_u64()?).ok()?;
    overflow(status, last.get("body")?.as_str()?)
}
