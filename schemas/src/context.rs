//! What a served model's request left out of the chat to fit the model's
//! context window, as its model call logs it (`request.context`), and the
//! one function that applies it: the collector builds the prompt it sends
//! with `Shortening::apply`, and the SFT export and `export verify` rebuild
//! the same prompt from the logged chat with it, so the exported prompt is
//! the one the model saw.
//!
//! The rule that chooses what to leave out is the collector's
//! (`magma_models::context`); this is only its record.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::chat::ChatMessage;

/// Messages shortened and dropped, by index into the chat (the call's
/// `model_calls.messages`, 0 the system message).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shortening {
    /// `(index, chars kept)`: the message's content cut to its first
    /// `chars kept` characters, followed by `omission(n)` for the `n` left out.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shortened: Vec<(usize, usize)>,
    /// Messages left out whole, ascending.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dropped: Vec<usize>,
}

/// What replaces the end of a shortened message's content.
pub fn omission(chars: usize) -> String {
    format!(" [... {chars} characters left out to fit the context window]")
}

/// `content` cut to its first `keep` characters and the omission note; the
/// content itself when it is no longer than that.
pub fn shorten_text(content: &str, keep: usize) -> String {
    let total = content.chars().count();
    if total <= keep {
        return content.to_string();
    }
    let cut = content.char_indices().nth(keep).map_or(content.len(), |(i, _)| i);
    format!("{}{}", &content[..cut], omission(total - keep))
}

impl Shortening {
    pub fn is_empty(&self) -> bool {
        self.shortened.is_empty() && self.dropped.is_empty()
    }

    /// The chat as it was sent: each shortened message cut, each dropped
    /// one left out. Indices past the chat's end are an error (a log that
    /// does not belong to this chat).
    pub fn apply(&self, chat: &[ChatMessage]) -> Result<Vec<ChatMessage>, String> {
        if let Some(&i) = self.shortened.iter().map(|(i, _)| i).chain(&self.dropped).find(|&&i| i >= chat.len()) {
            return Err(format!("the shortening names message {i} of a chat of {} messages", chat.len()));
        }
        let mut out = Vec::with_capacity(chat.len());
        for (i, m) in chat.iter().enumerate() {
            if self.dropped.binary_search(&i).is_ok() {
                continue;
            }
            let mut m = m.clone();
            if let Some(&(_, keep)) = self.shortened.iter().find(|(j, _)| *j == i) {
                m.content = shorten_text(&m.content, keep);
            }
            out.push(m);
        }
        Ok(out)
    }

    /// The shortening a model call's `request` logged (none when it logged
    /// no `context`, as for stand-ins and for a model without a known window).
    pub fn of_request(request: &Value) -> Result<Shortening, String> {
        match request.pointer("/context/shortening") {
            None | Some(Value::Null) => Ok(Shortening::default()),
            Some(v) => {
                let s: Shortening =
                    serde_json::from_value(v.clone()).map_err(|e| format!("request.context.shortening: {e}"))?;
                if !s.dropped.is_sorted() {
                    return Err("request.context.shortening: dropped is not ascending".into());
                }
                Ok(s)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chat() -> Vec<ChatMessage> {
        vec![
            ChatMessage::new("system", "rules"),
            ChatMessage::new("user", "task"),
            ChatMessage::new("assistant", "a"),
            ChatMessage::new("tool", "é".repeat(50)),
            ChatMessage::new("assistant", "b"),
            ChatMessage::new("tool", "ok"),
        ]
    }

    #[test]
    fn shortening_cuts_on_characters_and_says_how_many_went() {
        assert_eq!(shorten_text("abcdef", 10), "abcdef");
        assert_eq!(shorten_text("ééé", 1), format!("é{}", omission(2)));
        let s = Shortening { shortened: vec![(3, 4)], dropped: vec![4, 5] };
        let out = s.apply(&chat()).unwrap();
        assert_eq!(out.len(), 4);
        assert_eq!(out[3].content, format!("éééé{}", omission(46)));
    }

    #[test]
    fn a_shortening_round_trips_through_the_request_and_rejects_foreign_chats() {
        let s = Shortening { shortened: vec![(3, 4)], dropped: vec![4] };
        let request = serde_json::json!({ "context": { "shortening": s } });
        assert_eq!(Shortening::of_request(&request).unwrap(), s);
        assert_eq!(Shortening::of_request(&serde_json::json!({})).unwrap(), Shortening::default());
        assert!(s.apply(&chat()[..3]).is_err());
        let bad = serde_json::json!({ "context": { "shortening": { "dropped": [5, 2] } } });
        assert!(Shortening::of_request(&bad).is_err());
        let bad = serde_json::json!({ "context": { "shortening": { "dropped": "x" } } });
        assert!(Shortening::of_request(&bad).is_err());
    }
}
