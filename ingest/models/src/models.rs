//! The model specs of the command line (`--policy`, `--coach`, `--simuser`)
//! parsed into the traits' implementations: the built-in stand-ins, or a
//! served model (`openai:<base-url>[,<base-url>...]#<model>`). Above both the
//! traits and the client, so that neither needs the other.

use crate::coach::{Coach, OracleCoach};
use crate::error::{Error, Result};
use crate::openai::{Endpoint, OpenAiCoach, OpenAiPolicy, OpenAiSimUser};
use crate::policy::{NoisyOracle, Policy, Profile};
use crate::simuser::SimUser;

/// The `--coach` values this build has.
pub const COACHES: &[&str] = &["oracle", "none", "openai:<base-url>#<model>"];

/// Whether `spec` is a `--coach` value this build has.
pub fn is_coach(spec: &str) -> bool {
    matches!(spec, "oracle" | "none") || Endpoint::is_spec(spec)
}

/// The `--simuser` values this build has.
pub const SIMUSERS: &[&str] = &["template", "openai:<base-url>#<model>"];

/// Parses a `--policy` value: `noisy-oracle:small`, `noisy-oracle:large`,
/// `noisy-oracle:PATH` (a profile file) or `openai:<base-url>#<model>`.
pub fn parse_policy(spec: &str) -> Result<Box<dyn Policy>> {
    if let Some(profile) = spec.strip_prefix("noisy-oracle:") {
        return Ok(Box::new(NoisyOracle { profile: Profile::load(profile)? }));
    }
    if Endpoint::is_spec(spec) {
        return Ok(Box::new(OpenAiPolicy::parse(spec)?));
    }
    Err(Error::Usage(format!(
        "unknown policy {spec:?} (known: noisy-oracle:small, noisy-oracle:large, noisy-oracle:PATH, \
         openai:<base-url>#<model>)"
    )))
}

/// Parses a `--coach` value (`none` is no coach).
pub fn parse_coach(spec: &str) -> Result<Option<Box<dyn Coach>>> {
    match spec {
        "oracle" => Ok(Some(Box::new(OracleCoach::default()))),
        "none" => Ok(None),
        s if Endpoint::is_spec(s) => Ok(Some(Box::new(OpenAiCoach::parse(s)?))),
        other => Err(Error::Usage(format!("unknown coach {other:?} (known: {})", COACHES.join(", ")))),
    }
}

/// Parses a `--simuser` value; `template` is the built-in one (no model).
pub fn parse_simuser(spec: &str) -> Result<Option<Box<dyn SimUser>>> {
    match spec {
        "template" => Ok(None),
        s if Endpoint::is_spec(s) => Ok(Some(Box::new(OpenAiSimUser::parse(s)?))),
        other => Err(Error::Usage(format!("unknown simuser {other:?} (known: {})", SIMUSERS.join(", ")))),
    }
}
