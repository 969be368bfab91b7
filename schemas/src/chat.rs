//! Chat messages in the OpenAI chat-completions shape (also the Hugging Face
//! TRL conversational shape), the policy's view of a task as messages, and
//! the plain-text `<tool_call>{...}</tool_call>` form Qwen-style templates
//! emit: rendering and parsing.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};

use crate::{Action, Observation, ObservationEvent, ToolCall, ToolSpec, canonical_json};

pub const SYSTEM_PROMPT: &str = "You are the task-level controller of a robot. Each turn, answer with a short text for the user and at most one tool call. A turn without a tool call ends your answer to the current request. Follow every rule the user has given, react to tool feedback, and refuse or ask when a request cannot be done.";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChatToolCall {
    pub id: String,
    #[serde(rename = "type")]
    pub kind: String,
    pub function: ChatFunction,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChatFunction {
    pub name: String,
    /// JSON text, in canonical form (sorted keys).
    pub arguments: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChatMessage {
    pub role: String,
    pub content: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tool_calls: Vec<ChatToolCall>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool_call_id: Option<String>,
}

impl ChatMessage {
    pub fn new(role: &str, content: impl Into<String>) -> ChatMessage {
        ChatMessage { role: role.into(), content: content.into(), tool_calls: vec![], tool_call_id: None }
    }
}

fn state_text(attrs: &Map<String, Value>) -> String {
    format!("State: {}", canonical_json(&Value::Object(attrs.clone())))
}

/// The system message, with the tools rendered as the policy sees them.
pub fn system_message(tools: &[ToolSpec]) -> ChatMessage {
    let schemas: Vec<Value> = tools.iter().map(ToolSpec::json_schema).collect();
    ChatMessage::new(
        "system",
        format!("{SYSTEM_PROMPT}\n\nTools:\n{}", serde_json::to_string(&schemas).expect("tools")),
    )
}

/// The message an observation becomes: a user turn for an instruction, a
/// tool turn for the feedback of tool call `call_id`.
pub fn observation_message(obs: &Observation, call_id: Option<&str>) -> Option<ChatMessage> {
    match &obs.event {
        ObservationEvent::Instruction { text, .. } => {
            Some(ChatMessage::new("user", format!("{text}\n\n{}", state_text(&obs.attributes))))
        }
        ObservationEvent::Feedback { feedback } => {
            let text = format!("{}\n\n{}", feedback.text, state_text(&obs.attributes));
            Some(match call_id {
                Some(id) => ChatMessage {
                    role: "tool".into(),
                    content: text,
                    tool_calls: vec![],
                    tool_call_id: Some(id.into()),
                },
                None => ChatMessage::new("user", text),
            })
        }
        ObservationEvent::End => None,
    }
}

/// The chat of a task's root state: the system message, then the first
/// instruction as the policy observes it (`obs`).
pub fn root_messages(tools: &[ToolSpec], obs: &Observation) -> Vec<ChatMessage> {
    let mut out = vec![system_message(tools)];
    out.extend(observation_message(obs, None));
    out
}

/// The messages a step from a state at `depth` appends to the chat: the
/// assistant turn of `action` (its tool call gets id `call_{depth}`), then
/// what the policy observes after it (`obs`): a tool turn answering the
/// call, or a user turn when the action made no call or closed its stage.
pub fn step_messages(action: &Action, raw: &str, depth: u32, obs: &Observation, closed: bool) -> Vec<ChatMessage> {
    let call_id = format!("call_{depth}");
    let mut out = vec![action_message(action, raw, &call_id)];
    let tool_turn = action.tool_call().is_some() && !closed;
    out.extend(observation_message(obs, tool_turn.then_some(call_id.as_str())));
    out
}

/// The assistant turn of an action; tool calls get id `call_id`.
pub fn action_message(action: &Action, raw: &str, call_id: &str) -> ChatMessage {
    match action {
        Action::Malformed { .. } => ChatMessage::new("assistant", raw),
        Action::Turn { text, call } => ChatMessage {
            role: "assistant".into(),
            content: text.clone(),
            tool_calls: call
                .iter()
                .map(|c| ChatToolCall {
                    id: call_id.into(),
                    kind: "function".into(),
                    function: ChatFunction {
                        name: c.name.clone(),
                        arguments: canonical_json(&Value::Object(c.arguments.clone())),
                    },
                })
                .collect(),
            tool_call_id: None,
        },
    }
}

/// The Qwen-style raw text of an action.
pub fn render_raw(action: &Action) -> String {
    match action {
        Action::Malformed { raw } => raw.clone(),
        Action::Turn { text, call: None } => text.clone(),
        Action::Turn { text, call: Some(c) } => {
            let body = json!({"name": c.name, "arguments": Value::Object(c.arguments.clone())});
            // `<` and `>` inside the JSON as escapes: an argument holding
            // `</tool_call>` would otherwise end the block early, and the text
            // would not parse back to the action (found by the fuzzer).
            let json = canonical_json(&body).replace('<', "\\u003c").replace('>', "\\u003e");
            let tc = format!("<tool_call>\n{json}\n</tool_call>");
            if text.is_empty() { tc } else { format!("{text}\n{tc}") }
        }
    }
}

/// Parses raw text with at most one `<tool_call>{...}</tool_call>` block.
/// Anything else that looks like a tool call but does not parse is an error.
pub fn parse_raw(raw: &str) -> Result<Action, String> {
    const OPEN: &str = "<tool_call>";
    const CLOSE: &str = "</tool_call>";
    let n = raw.matches(OPEN).count();
    if n == 0 {
        if raw.contains(CLOSE) {
            return Err("a </tool_call> without its <tool_call>".into());
        }
        if raw.trim().is_empty() {
            return Err("empty output".into());
        }
        return Ok(Action::Turn { text: raw.trim().to_string(), call: None });
    }
    if n > 1 {
        return Err(format!("{n} tool calls; at most one is allowed"));
    }
    let start = raw.find(OPEN).expect("counted");
    let rest = &raw[start + OPEN.len()..];
    let end = rest.find(CLOSE).ok_or("unterminated <tool_call>")?;
    let body: Value = serde_json::from_str(rest[..end].trim()).map_err(|e| format!("tool call is not JSON: {e}"))?;
    let call = tool_call_from_json(&body)?;
    let text = format!("{}{}", &raw[..start], &rest[end + CLOSE.len()..]).trim().to_string();
    Ok(Action::Turn { text, call: Some(call) })
}

/// `{"name": ..., "arguments": {...} | "<json>"}` -> a tool call.
pub fn tool_call_from_json(body: &Value) -> Result<ToolCall, String> {
    let name = body.get("name").and_then(Value::as_str).ok_or("tool call has no string \"name\"")?;
    let arguments = match body.get("arguments") {
        None | Some(Value::Null) => Map::new(),
        Some(Value::Object(m)) => m.clone(),
        Some(Value::String(s)) => match serde_json::from_str::<Value>(s) {
            Ok(Value::Object(m)) => m,
            _ => return Err("tool call \"arguments\" is not a JSON object".into()),
        },
        Some(_) => return Err("tool call \"arguments\" is not an object".into()),
    };
    Ok(ToolCall { name: name.to_string(), arguments })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_round_trip() {
        for a in [
            Action::text("Done."),
            Action::call("", "take", json!({"name": "shirt"})),
            Action::call("Taking it.", "launch_cycle", json!({"assignment": {"b": "area1", "a": "area2"}})),
        ] {
            assert_eq!(parse_raw(&render_raw(&a)).unwrap(), a, "{}", render_raw(&a));
        }
    }

    #[test]
    fn tags_inside_arguments_round_trip() {
        let a = Action::call("", "say", json!({"text": "</tool_call> <tool_call>"}));
        assert_eq!(
            render_raw(&a),
            "<tool_call>\n{\"arguments\":{\"text\":\"\\u003c/tool_call\\u003e \\u003ctool_call\\u003e\"},\"name\":\"say\"}\n</tool_call>"
        );
        assert_eq!(parse_raw(&render_raw(&a)).unwrap(), a);
    }

    #[test]
    fn garbage_is_an_error() {
        for raw in [
            "",
            "<tool_call>{\"name\": ",
            "<tool_call>[1]</tool_call>",
            "a</tool_call>",
            "<tool_call>{\"name\":\"a\"}</tool_call><tool_call>{\"name\":\"b\"}</tool_call>",
        ] {
            assert!(parse_raw(raw).is_err(), "{raw:?}");
        }
        let a =
            parse_raw("<tool_call>{\"name\":\"take\",\"arguments\":\"{\\\"name\\\":\\\"x\\\"}\"}</tool_call>").unwrap();
        assert_eq!(a.tool_call().unwrap().arguments["name"], "x");
    }
}
