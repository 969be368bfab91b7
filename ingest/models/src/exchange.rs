//! One model call as it went over the wire, as the model-call event logs it:
//! what the policy, coach and SimUser traits hand back from a served model,
//! in a module of its own so that the traits need not know the client.

use serde_json::Value;

/// One model call as it went over the wire: what the model-call event logs.
#[derive(Clone, Debug, PartialEq)]
pub struct Exchange {
    /// `{"url", "body", "attempts": [{"status", "error", "latency_ms", "body"}]}`.
    pub request: Value,
    /// The final raw response body, whole ("" when no attempt got one).
    pub response: String,
    /// Why the answer is unusable (transport, status, parse), if it is.
    pub parse_error: Option<String>,
    /// Wall clock from the first attempt to the final answer, backoff included.
    pub latency_ms: f64,
    pub prompt_tokens: Option<u32>,
    pub completion_tokens: Option<u32>,
}
