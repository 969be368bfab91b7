//! A node of a rollout tree as the collectors and the coach hold it: its id,
//! its world, and the chat the policy saw there. Its own module, below both
//! the collection machinery (`collect`) and the coach, which reads the
//! failed stage's nodes.

use magma_replay::World;
use magma_schemas::chat::ChatMessage;

/// A state in the tree being built, with what the policy saw to reach it.
#[derive(Clone)]
pub struct NodeRef {
    pub id: u64,
    pub world: World,
    pub depth: u32,
    /// The chat the policy sees in this state.
    pub messages: Vec<ChatMessage>,
    /// The `chat_message` ids of `messages`, one each.
    pub message_ids: Vec<u64>,
}
