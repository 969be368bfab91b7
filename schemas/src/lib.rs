//! Shared vocabulary of magma-lake: scenario ids, tool specs and calls, actions,
//! feedback, failure classes and observations. Pure data, no I/O.

// Library code says why it cannot fail (`expect`) or returns the error
// (tests may unwrap: clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod action;
pub mod chat;
pub mod context;
pub mod error_kind;
pub mod events;
pub mod tables;
pub mod tool;

pub use action::{
    Action, FailureClass, Feedback, FeedbackStatus, Observation, ObservationEvent, ToolCall, canonical_json,
};
pub use error_kind::ErrorKind;
pub use tool::{ParamSpec, ParamType, ToolSpec};

use serde::{Deserialize, Serialize};

/// Version of the task-spec, event and table formats. Bumped on any change
/// that would make an old lake replay or read differently. 2: the binary
/// state hash (2026-12-16) and the transitions' `action_digest` column. 3:
/// the `chat_messages` table, logged once per message, which model calls
/// name by id (`model_calls.messages`) instead of carrying their chat; the
/// tasks' `tools`. 4 (2026-12-17): the Table 2 protocol — the stage
/// budget's recovery allowance (`replay::RECOVERY_ALLOWANCE`, so state
/// hashes of perturbed stages change), the `repair_steps` table and the
/// `coach_repair` role (AutoTraj's one-call repair), `no-coach` as
/// Best-of-N with the small policy — and the lake's integrity: commit
/// records hold, beside each file's blake3, the hashes of a Parquet file's
/// segments (column chunks, footer) that readers check as they read,
/// written as one JSON line; batches are written in the run's `staging/`
/// folder, outside every folder a reader lists; the run's `writer.lock`.
/// 5 (2026-12-17): one feedback code for one event across scenarios (the
/// texts stay each scenario's): a take while the gripper holds something
/// is `gripper_full` (Sorting's `hand_full`, Laundry's `gripper_occupied`),
/// a put with nothing held `nothing_held` (Color Sorting's
/// `empty_gripper`), a put that lands outside its target
/// `missed_container` (Color Sorting's `missed_box`, Laundry's
/// `missed_drum`).
pub const FORMAT_VERSION: u32 = 5;

/// The seven scenarios of the paper's Appendix "Scenario Definitions".
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum), value(rename_all = "snake_case"))]
#[serde(rename_all = "snake_case")]
pub enum ScenarioId {
    WarehouseSorting,
    MakeCoffee,
    ColorSorting,
    Laundry,
    Delivery,
    PressButton,
    Sorting,
}

impl ScenarioId {
    pub const ALL: [ScenarioId; 7] = [
        ScenarioId::WarehouseSorting,
        ScenarioId::MakeCoffee,
        ScenarioId::ColorSorting,
        ScenarioId::Laundry,
        ScenarioId::Delivery,
        ScenarioId::PressButton,
        ScenarioId::Sorting,
    ];

    /// The snake_case name used in plans, tables and the CLI.
    pub fn name(self) -> &'static str {
        match self {
            ScenarioId::WarehouseSorting => "warehouse_sorting",
            ScenarioId::MakeCoffee => "make_coffee",
            ScenarioId::ColorSorting => "color_sorting",
            ScenarioId::Laundry => "laundry",
            ScenarioId::Delivery => "delivery",
            ScenarioId::PressButton => "press_button",
            ScenarioId::Sorting => "sorting",
        }
    }

    /// The paper's display name.
    pub fn title(self) -> &'static str {
        match self {
            ScenarioId::WarehouseSorting => "Warehouse Sorting",
            ScenarioId::MakeCoffee => "Make Coffee",
            ScenarioId::ColorSorting => "Color Sorting",
            ScenarioId::Laundry => "Laundry",
            ScenarioId::Delivery => "Delivery",
            ScenarioId::PressButton => "Press Button",
            ScenarioId::Sorting => "Sorting (OOD)",
        }
    }

    pub fn from_name(name: &str) -> Option<ScenarioId> {
        ScenarioId::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl std::fmt::Display for ScenarioId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A 128-bit state hash, rendered as 32 lowercase hex digits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub struct StateHash(pub [u8; 16]);

impl StateHash {
    pub fn hex(&self) -> String {
        let mut s = String::with_capacity(32);
        for b in self.0 {
            s.push_str(&format!("{b:02x}"));
        }
        s
    }
}

impl std::fmt::Display for StateHash {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.hex())
    }
}

impl From<StateHash> for String {
    fn from(h: StateHash) -> String {
        h.hex()
    }
}

impl TryFrom<String> for StateHash {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        if s.len() != 32 {
            return Err(format!("state hash must be 32 hex digits, got {s:?}"));
        }
        let mut out = [0u8; 16];
        for (i, chunk) in s.as_bytes().chunks(2).enumerate() {
            let txt = std::str::from_utf8(chunk).map_err(|e| e.to_string())?;
            out[i] = u8::from_str_radix(txt, 16).map_err(|e| format!("bad hex in {s:?}: {e}"))?;
        }
        Ok(StateHash(out))
    }
}
