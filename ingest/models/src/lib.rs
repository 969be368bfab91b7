//! The model side: the policy, coach and SimUser traits, the built-in
//! stand-ins, the served client for OpenAI-compatible servers (a pool of
//! endpoints, the request scheduler, https, the context window), the prompt
//! templates, and the specs of the command line parsed into the traits'
//! implementations (`models`). Knows nothing of the lake or the collectors:
//! a call hands back its `Exchange`, which the collectors log.

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod coach;
pub mod context;
pub mod error;
pub mod exchange;
pub mod health;
pub mod models;
pub mod node;
pub mod openai;
pub mod openai_stub;
pub mod policy;
pub mod pool;
pub mod prompts;
pub mod simuser;
pub mod window;

pub use error::{Error, ErrorKind, Result};
