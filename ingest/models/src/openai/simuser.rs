//! The served SimUser (`OpenAiSimUser`): each stage's instruction realized
//! once per task; an answer that is not one instruction falls back to the
//! template text.

use super::*;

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
