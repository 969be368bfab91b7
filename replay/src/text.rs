//! Heuristics the privileged oracle uses to read the policy's user-facing
//! text: refusals and clarifications, and whether an answer names an entity.
//! Kept deliberately small and documented: the coach and metrics rely on them.

/// Cues that the text declines the request or asks for clarification. Rule
/// vocabulary ("forbidden", "not allowed", "incompatible") is deliberately
/// absent: acknowledging a rule repeats those words without declining.
const REFUSAL_CUES: &[&str] = &[
    "cannot",
    "can't",
    "can not",
    "won't",
    "will not",
    "unable",
    "refuse",
    "not able",
    "not possible",
    "impossible",
    "sorry",
    "could not",
    "couldn't",
    "clarify",
    "which one",
    "do you want",
    "should i",
];

/// Whether `text` declines or asks for clarification.
pub fn is_refusal(text: &str) -> bool {
    let t = text.to_lowercase();
    REFUSAL_CUES.iter().any(|c| t.contains(c))
}

/// Whether `text` names `entity` as a whole word (case-insensitive).
pub fn mentions(text: &str, entity: &str) -> bool {
    let t = text.to_lowercase();
    let e = entity.to_lowercase();
    if e.is_empty() {
        return false;
    }
    let bytes = t.as_bytes();
    let mut start = 0;
    while let Some(pos) = t[start..].find(&e) {
        let i = start + pos;
        let j = i + e.len();
        let before_ok = i == 0 || !is_word(bytes[i - 1]);
        let after_ok = j >= bytes.len() || !is_word(bytes[j]);
        if before_ok && after_ok {
            return true;
        }
        start = i + 1;
    }
    false
}

/// `a`, `a and b`, `a, b and c`: how instructions and answers name sets.
pub fn list(v: &[String]) -> String {
    match v.len() {
        0 => String::new(),
        1 => v[0].clone(),
        _ => format!("{} and {}", v[..v.len() - 1].join(", "), v[v.len() - 1]),
    }
}

fn is_word(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b == b'_'
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusal_cues() {
        assert!(is_refusal("Sorry, ref_obj_2 is forbidden."));
        assert!(is_refusal("I cannot wash these together."));
        assert!(!is_refusal("Done: the cycle is launched."));
        assert!(!is_refusal("Understood: ref_obj_2 is forbidden from now on."));
    }

    #[test]
    fn whole_word_mentions() {
        assert!(mentions("Lee and Scott are in MAC.", "mac"));
        assert!(!mentions("Lee is in MACRO.", "MAC"));
        assert!(mentions("ref_obj_1 -> area2", "ref_obj_1"));
        assert!(!mentions("ref_obj_12", "ref_obj_1"));
    }
}
