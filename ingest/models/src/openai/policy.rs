//! The served policy (`OpenAiPolicy`): the task's tools as `tools`, an answer
//! as `tool_calls` or the `<tool_call>` text form, anything else a format
//! failure; the `B` samples of a state sent at once.

use super::*;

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

pub(super) fn malformed(m: &Message, why: String) -> Sample {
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
pub(super) fn as_text(m: &ChatMessage) -> ChatMessage {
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
