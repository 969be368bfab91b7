//! SimUser (paper Appendix "User Simulation and Semantic Randomization"):
//! the linguistic realization of each stage's instruction. The default,
//! `template`, is the built-in one: the task generator already drew a
//! paraphrase template (`data/scenarios/*.toml`) for every stage, so it makes
//! no call. A model SimUser (`openai:<base-url>#<model>`) rewrites that text
//! once per stage of a task, keeping the latent goal and rules; every branch
//! that reaches the stage reads the same realization (matched conditions
//! across siblings), the call is a `simuser` model-call event, and the text
//! the policy read is the stage-start event's `instruction`, which replay uses.

use serde_json::Value;

use crate::exchange::Exchange;

/// What SimUser is given for stage `stage`.
pub struct SimUserRequest<'a> {
    pub stage: u32,
    /// The template realization the task generator drew.
    pub instruction: &'a str,
    /// The latent task `z` the instruction must keep (privileged).
    pub latent: &'a Value,
    /// The instructions of the earlier stages, as the policy read them.
    pub earlier: &'a [String],
}

/// A realization: the new text (`None` keeps the template's) and the call.
pub struct Realized {
    pub text: Option<String>,
    pub exchange: Option<Exchange>,
}

pub trait SimUser: Send + Sync {
    /// The model name logged with every call.
    fn model(&self) -> String;
    fn realize(&self, req: &SimUserRequest<'_>, seed: u64) -> Realized;
    /// A served model's endpoint health (`health`): a campaign stops when
    /// it is down.
    fn health(&self) -> Option<&crate::health::Health> {
        None
    }
}
