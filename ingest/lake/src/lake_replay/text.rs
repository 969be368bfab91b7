//! What `replay state` prints: `NodeState::text` composed of
//! `state_text_head`, one `history_line` per message and `state_text_tail`,
//! and `NodeState::to_json`, the one definition of `replay state --json`
//! (SQL's `replay_state` prints it too).

use super::*;

impl NodeState {
    /// What `magma replay state --json` prints and SQL's `replay_state`
    /// returns: the node as logged, the replayed state hash, the
    /// observation, the chat the policy saw, and the privileged state.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "node": self.node,
            "state_hash": self.replayed_hash,
            "observation": self.observation,
            "history": self.history,
            "privileged": self.world.latent(),
        })
    }
}

impl NodeState {
    /// The text `magma replay state` prints: `state_text_head`, a
    /// `history_line` per message of the chat, `state_text_tail`.
    pub fn text(&self) -> String {
        let mut s = state_text_head(&self.node, &self.replayed_hash, &self.observation, self.history.len());
        for m in &self.history {
            s.push_str(&history_line(m));
        }
        s.push_str(&state_text_tail(&self.world.latent()));
        s
    }
}

/// `serde_json::to_string` of a value that always serializes (plain data).
pub(super) fn json_line<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|e| format!("<unserializable: {e}>"))
}

/// The replayed state's text up to its history: the node, the replayed
/// hash (against the logged one), the observation, and the history's
/// heading. `NodeState::text` and `magma report` (which stores the history
/// lines once per node, not once per descendant) compose it the same way.
pub fn state_text_head(node: &Node, replayed_hash: &str, observation: &Observation, history_len: usize) -> String {
    let verdict = if replayed_hash == node.state_hash {
        "matches the log".to_string()
    } else {
        format!("differs from the logged {}", node.state_hash)
    };
    format!(
        "node {} (task {}, stage {}, depth {}, origin {})\nstate hash {replayed_hash} ({verdict})\n\nobservation:\n  {}\n\nhistory the policy saw ({history_len} messages):\n",
        node.node,
        node.task,
        node.stage,
        node.depth,
        node.origin.name(),
        json_line(observation),
    )
}

/// One message of the history in the replayed state's text: its role, its
/// first line, and its tool calls.
pub fn history_line(m: &ChatMessage) -> String {
    let calls: Vec<String> =
        m.tool_calls.iter().map(|c| format!("{}({})", c.function.name, c.function.arguments)).collect();
    let first = m.content.lines().next().unwrap_or("");
    let calls = if calls.is_empty() { String::new() } else { format!(" -> {}", calls.join(", ")) };
    format!("  [{}] {first}{calls}\n", m.role)
}

/// The replayed state's text after its history: the privileged state
/// (`World::latent`).
pub fn state_text_tail(latent: &serde_json::Value) -> String {
    format!("\nPRIVILEGED (never shown to the policy):\n  {}\n", json_line(latent))
}
