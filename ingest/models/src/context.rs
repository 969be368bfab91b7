//! Keeping a served model's request inside its context window.
//!
//! The window is the model's (`#model?ctx=N` in the spec, else what the
//! server's `/v1/models` says: `max_model_len`, `context_length`,
//! `context_window` or `meta.n_ctx`). A request's prompt is estimated from
//! its bytes at the fewest bytes per token that this model's answered calls
//! of this task reported (`usage.prompt_tokens`; `BYTES_PER_TOKEN_START`
//! before the first answer), so the estimate is a function of the task's
//! own calls in call order and the lake stays the same whatever the
//! concurrency. The budget is the window less `max_tokens` and a margin for
//! the chat template.
//!
//! A prompt over its budget is shortened by one rule (`fit`): the system
//! message (the rules and the tools), every user turn (the task's
//! instructions) and the last `RECENT` messages are kept; older tool
//! outputs are cut to their first `TOOL_OUTPUT_KEEP` characters, oldest
//! first, until the prompt fits; then older steps (an assistant turn with
//! the tool outputs that answer it) are dropped, oldest first; last, the
//! recent tool outputs but the newest are cut too. A prompt still over
//! its budget is sent as it is then (the server has the last word). The call
//! logs what was left out (`request.context.shortening`, a
//! `magma_schemas::context::Shortening`) with the window, the budget and
//! the estimate, so the export rebuilds the prompt that was sent.
//!
//! A server that refuses a prompt as too long anyway (HTTP 400 naming its
//! token count, as vLLM, SGLang, llama.cpp and OpenAI word it) gets one
//! more request, fitted at the bytes per token its refusal implies.

use std::collections::BTreeMap;

use magma_schemas::chat::ChatMessage;
use magma_schemas::context::Shortening;
use serde_json::Value;

/// Bytes per token assumed before a model's first answer in a task: fewer
/// than English text or JSON take with common tokenizers (about 3.5 to 4),
/// so the first estimate errs long.
pub const BYTES_PER_TOKEN_START: f64 = 3.0;
/// Messages at the end of the chat that are never shortened or dropped.
pub const RECENT: usize = 6;
/// Characters an older tool output keeps (its feedback line and the start
/// of the state it reports).
pub const TOOL_OUTPUT_KEEP: usize = 160;
/// Tokens kept free beside `max_tokens`: the chat template's own tokens.
pub const MARGIN_TOKENS: u32 = 32;

/// What one task's calls taught of each model: the fewest bytes per token
/// its answered calls reported, and the window a refusal named when
/// neither the spec nor the server's listing gave one. The task's collector
/// keeps it, updated in call order, so it depends on nothing but the
/// task's own calls.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rates(BTreeMap<String, Learned>);

#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Learned {
    bytes_per_token: Option<f64>,
    window: Option<u32>,
}

impl Rates {
    pub fn bytes_per_token(&self, model: &str) -> f64 {
        self.0.get(model).and_then(|l| l.bytes_per_token).unwrap_or(BYTES_PER_TOKEN_START)
    }

    /// The window a refusal named for `model`, if one did.
    pub fn window(&self, model: &str) -> Option<u32> {
        self.0.get(model).and_then(|l| l.window)
    }

    /// A call to `model` whose request body was `bytes` long and whose
    /// prompt the server counted as `tokens`.
    pub fn observe(&mut self, model: &str, bytes: usize, tokens: u32) {
        if tokens == 0 || bytes == 0 {
            return;
        }
        let r = bytes as f64 / f64::from(tokens);
        let l = self.0.entry(model.to_string()).or_default();
        l.bytes_per_token = Some(l.bytes_per_token.map_or(r, |b| b.min(r)));
    }

    /// A refusal of `model`'s that named its window.
    pub fn learn_window(&mut self, model: &str, window: u32) {
        self.0.entry(model.to_string()).or_default().window = Some(window);
    }
}

/// Tokens in a prompt of `bytes` at `bytes_per_token`.
pub fn estimate(bytes: usize, bytes_per_token: f64) -> u32 {
    (bytes as f64 / bytes_per_token.max(0.5)).ceil().min(f64::from(u32::MAX)) as u32
}

/// Prompt tokens a request may take in a window of `window` tokens.
pub fn budget(window: u32, max_tokens: u32) -> u32 {
    window.saturating_sub(max_tokens).saturating_sub(MARGIN_TOKENS + window / 50)
}

/// The rules and the task: never shortened or dropped.
fn core(chat: &[ChatMessage], i: usize) -> bool {
    i == 0 || matches!(chat[i].role.as_str(), "system" | "user")
}

fn recent(chat: &[ChatMessage], i: usize) -> bool {
    i + RECENT >= chat.len()
}

fn protected(chat: &[ChatMessage], i: usize) -> bool {
    core(chat, i) || recent(chat, i)
}

fn long_tool_output(m: &ChatMessage) -> bool {
    m.role == "tool" && m.content.chars().count() > TOOL_OUTPUT_KEEP
}

/// The shortening of `chat` the rule gives: the first step at which
/// `fits(sent chat)` holds, or all the rule can leave out when none does.
pub fn fit(chat: &[ChatMessage], mut fits: impl FnMut(&[ChatMessage]) -> bool) -> Shortening {
    let mut s = Shortening::default();
    let sent = |s: &Shortening| s.apply(chat).unwrap_or_default();
    if fits(chat) {
        return s;
    }
    for i in 0..chat.len() {
        if !protected(chat, i) && long_tool_output(&chat[i]) {
            s.shortened.push((i, TOOL_OUTPUT_KEEP));
            if fits(&sent(&s)) {
                return s;
            }
        }
    }
    let mut i = 0;
    while i < chat.len() {
        if protected(chat, i) || chat[i].role != "assistant" {
            i += 1;
            continue;
        }
        // The step: the assistant turn and the tool outputs answering it,
        // dropped together (a tool output without its call is refused).
        let mut end = i + 1;
        while end < chat.len() && chat[end].role == "tool" {
            end += 1;
        }
        if (i..end).any(|j| protected(chat, j)) {
            break;
        }
        s.dropped.extend(i..end);
        s.shortened.retain(|(j, _)| !(i..end).contains(j));
        if fits(&sent(&s)) {
            return s;
        }
        i = end;
    }
    // Last, the recent tool outputs but the newest, oldest first: the
    // steps stay, their feedback lines with them.
    for i in 0..chat.len().saturating_sub(1) {
        if recent(chat, i) && !core(chat, i) && long_tool_output(&chat[i]) {
            s.shortened.push((i, TOOL_OUTPUT_KEEP));
            s.shortened.sort_unstable();
            if fits(&sent(&s)) {
                return s;
            }
        }
    }
    s
}

/// What a refusal for length says: the prompt's tokens and the window, as
/// far as it says them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Overflow {
    pub prompt_tokens: Option<u32>,
    pub window: Option<u32>,
}

/// The first number within a few characters after `phrase` in `text`.
fn number_after(text: &str, phrase: &str) -> Option<u32> {
    let at = text.find(phrase)? + phrase.len();
    let rest: String = text[at..].chars().take(16).collect();
    let start = rest.find(|c: char| c.is_ascii_digit())?;
    let digits: String = rest[start..].chars().take_while(char::is_ascii_digit).collect();
    digits.parse().ok()
}

/// The number right before `phrase` in `text` (`4072 in the messages`).
fn number_before(text: &str, phrase: &str) -> Option<u32> {
    let at = text.find(phrase)?;
    let head = text[..at].trim_end();
    let digits: String = head.chars().rev().take_while(char::is_ascii_digit).collect();
    digits.chars().rev().collect::<String>().parse().ok()
}

/// A 400 whose body says the prompt is too long for the model: what it
/// says of the prompt's tokens and the window. `None` for any other
/// refusal.
pub fn overflow(status: u16, body: &str) -> Option<Overflow> {
    if status != 400 && status != 413 {
        return None;
    }
    // llama.cpp's server: {"error": {"type": "exceed_context_size_error",
    // "n_prompt_tokens": N, "n_ctx": W, ...}}.
    if let Ok(v) = serde_json::from_str::<Value>(body) {
        let e = v.get("error").unwrap_or(&v);
        if e.get("type").and_then(Value::as_str) == Some("exceed_context_size_error") {
            let n = |k: &str| e.get(k).and_then(Value::as_u64).and_then(|n| u32::try_from(n).ok());
            return Some(Overflow { prompt_tokens: n("n_prompt_tokens"), window: n("n_ctx") });
        }
    }
    let t = body.to_ascii_lowercase();
    let about_length =
        ["context length", "context window", "context size", "maximum context"].iter().any(|p| t.contains(p));
    if !about_length {
        return None;
    }
    let window = number_after(&t, "maximum context length is")
        .or_else(|| number_after(&t, "context window of"))
        .or_else(|| number_after(&t, "model's context length ("))
        .or_else(|| number_after(&t, "context size ("));
    let prompt_tokens = number_before(&t, "in the messages")
        .or_else(|| number_after(&t, "your messages resulted in"))
        .or_else(|| number_after(&t, "request has"))
        .or_else(|| number_after(&t, "the input ("))
        .or_else(|| number_after(&t, "requested tokens ("))
        .or_else(|| number_after(&t, "prompt is"));
    Some(Overflow { prompt_tokens, window })
}

/// The context window `/v1/models` gives for `model`: the entry whose `id`
/// is the model, its `max_model_len` (vLLM), `context_length`,
/// `context_window`, `max_context_length` or `meta.n_ctx`. Not
/// `meta.n_ctx_train`: the length a model was trained at is not the one a
/// server was started with.
pub fn window_in_models(body: &str, model: &str) -> Option<u32> {
    let v: Value = serde_json::from_str(body).ok()?;
    let entry = v.get("data")?.as_array()?.iter().find(|m| m.get("id").and_then(Value::as_str) == Some(model))?;
    ["/max_model_len", "/context_length", "/context_window", "/max_context_length", "/meta/n_ctx"]
        .iter()
        .find_map(|p| entry.pointer(p).and_then(Value::as_u64))
        .and_then(|n| u32::try_from(n).ok())
        .filter(|&n| n > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chat(steps: usize, output: usize) -> Vec<ChatMessage> {
        let mut c = vec![ChatMessage::new("system", "rules and tools"), ChatMessage::new("user", "the task")];
        for i in 0..steps {
            c.push(ChatMessage::new("assistant", format!("step {i}")));
            c.push(ChatMessage::new("tool", format!("ok {i} State: {}", "x".repeat(output))));
        }
        c
    }

    fn size(c: &[ChatMessage]) -> usize {
        serde_json::to_string(c).unwrap().len()
    }

    #[test]
    fn a_chat_that_fits_is_sent_whole() {
        let c = chat(10, 400);
        assert!(fit(&c, |_| true).is_empty());
    }

    #[test]
    fn older_tool_outputs_go_first_then_older_steps_and_the_core_stays() {
        let c = chat(10, 400);
        let whole = size(&c);
        // Room for all the steps once older outputs are cut.
        let s = fit(&c, |m| size(m) <= whole - 1000);
        assert!(s.dropped.is_empty(), "{s:?}");
        assert_eq!(s.shortened.first(), Some(&(3, TOOL_OUTPUT_KEEP)), "the oldest output first");
        // Room for little: steps are dropped oldest first, in whole steps.
        let s = fit(&c, |m| size(m) <= 1700);
        let sent = s.apply(&c).unwrap();
        assert!(size(&sent) <= 1700, "{}", size(&sent));
        assert_eq!(s.dropped.first(), Some(&2));
        assert!(s.dropped.chunks(2).all(|p| c[p[0]].role == "assistant" && c[p[1]].role == "tool"));
        assert_eq!(&sent[..2], &c[..2], "the rules and the task stay");
        assert_eq!(&sent[sent.len() - RECENT..], &c[c.len() - RECENT..], "the recent steps stay whole");
        // Room for nothing: all the rule can leave out. The core and the
        // recent steps stay, their tool outputs cut but the newest.
        let s = fit(&c, |_| false);
        let sent = s.apply(&c).unwrap();
        assert_eq!(sent.len(), 2 + RECENT);
        assert_eq!(sent.last(), c.last());
        let cut = |m: &ChatMessage| m.content.ends_with("characters left out to fit the context window]");
        assert_eq!(sent.iter().filter(|m| cut(m)).count(), RECENT / 2 - 1);
    }

    #[test]
    fn the_rate_is_the_fewest_bytes_per_token_seen_for_that_model() {
        let mut r = Rates::default();
        assert_eq!(r.bytes_per_token("m"), BYTES_PER_TOKEN_START);
        r.observe("m", 4000, 1000);
        r.observe("m", 3500, 1000);
        r.observe("m", 5000, 1000);
        r.observe("other", 1000, 0);
        assert_eq!(r.bytes_per_token("m"), 3.5);
        assert_eq!(r.bytes_per_token("other"), BYTES_PER_TOKEN_START);
        assert_eq!(estimate(3500, 3.5), 1000);
        assert_eq!(budget(4096, 512), 4096 - 512 - 32 - 81);
        assert_eq!(budget(100, 512), 0);
    }

    #[test]
    fn refusals_for_length_are_read_as_each_server_words_them() {
        let llama = r#"{"error":{"code":400,"message":"the request exceeds the available context size (4096 tokens), try increasing it","type":"exceed_context_size_error","n_prompt_tokens":5012,"n_ctx":4096}}"#;
        assert_eq!(overflow(400, llama), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        let vllm = r#"{"object":"error","message":"This model's maximum context length is 4096 tokens. However, you requested 5140 tokens (5012 in the messages, 128 in the completion). Please reduce the length of the messages or completion.","type":"BadRequestError","code":400}"#;
        assert_eq!(overflow(400, vllm), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        let vllm_new =
            "This model's maximum context length is 4096 tokens. However, your request has 5012 input tokens.";
        assert_eq!(overflow(400, vllm_new), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        let sglang = "The input (5012 tokens) is longer than the model's context length (4096 tokens).";
        assert_eq!(overflow(400, sglang), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        let llama_py = "Requested tokens (5012) exceed context window of 4096";
        assert_eq!(overflow(400, llama_py), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        let openai =
            "This model's maximum context length is 4096 tokens. However, your messages resulted in 5012 tokens.";
        assert_eq!(overflow(400, openai), Some(Overflow { prompt_tokens: Some(5012), window: Some(4096) }));
        assert_eq!(overflow(400, "unknown tool"), None);
        assert_eq!(overflow(500, vllm), None);
    }

    #[test]
    fn the_window_is_read_from_the_models_listing() {
        let vllm = r#"{"object":"list","data":[{"id":"Qwen/Qwen3-4B","object":"model","max_model_len":32768}]}"#;
        assert_eq!(window_in_models(vllm, "Qwen/Qwen3-4B"), Some(32768));
        assert_eq!(window_in_models(vllm, "other"), None);
        let llama = r#"{"data":[{"id":"m","meta":{"n_ctx_train":8192}}]}"#;
        assert_eq!(window_in_models(llama, "m"), None, "the training length is not the server's");
        let lm = r#"{"data":[{"id":"m","context_length":4096}]}"#;
        assert_eq!(window_in_models(lm, "m"), Some(4096));
        assert_eq!(window_in_models("not json", "m"), None);
    }
}
