//! The generic loop of Appendix "Dynamic Task Building": request generators
//! with a state-dependent weight (0 = not admissible), a stage constructor and
//! a state update, composed until nothing is admissible or the target-step
//! budget is reached.

use crate::data::{DataError, ScenarioData};
use crate::rng::Rng;
use crate::scenario::Stage;

/// Upper bound on stages per task whatever the step budget.
pub const STAGES_MAX: usize = 24;

/// The stages a request generator built.
pub type StagesBuilt<R> = Result<Vec<Stage<R>>, DataError>;

/// One request generator over the generator's symbolic state `St`.
pub struct Primitive<St, R> {
    pub name: &'static str,
    /// Sampling weight in the current state; 0 when not admissible.
    pub weight: fn(&St) -> u32,
    /// Builds the stage(s) and applies the state update.
    pub build: fn(&mut St, &mut Rng, &ScenarioData) -> StagesBuilt<R>,
}

/// Composes stages from `prims` starting at `state`. A sampled request whose
/// stages would pass `steps_cap` ends the task.
pub fn compose<St: Clone, R>(
    mut state: St,
    prims: &[Primitive<St, R>],
    first: &[Stage<R>],
    rng: &mut Rng,
    data: &ScenarioData,
    steps_cap: u32,
) -> Result<Vec<Stage<R>>, DataError>
where
    R: Clone,
{
    let mut stages: Vec<Stage<R>> = first.to_vec();
    let mut steps: u32 = stages.iter().map(|s| s.steps_min).sum();
    while stages.len() < STAGES_MAX {
        let weights: Vec<u32> = prims.iter().map(|p| (p.weight)(&state)).collect();
        let Some(i) = rng.weighted(&weights) else { break };
        let mut next = state.clone();
        let built = (prims[i].build)(&mut next, rng, data)?;
        let add: u32 = built.iter().map(|s| s.steps_min).sum();
        if built.is_empty() || steps + add > steps_cap {
            break;
        }
        steps += add;
        stages.extend(built);
        state = next;
    }
    Ok(stages)
}
