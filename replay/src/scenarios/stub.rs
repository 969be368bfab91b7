//! Temporary stand-in used while a scenario is being written; removed once
//! all seven exist.

#[macro_export]
macro_rules! stub_scenario {
    ($name:ident, $id:expr) => {
        #[derive(Clone, Debug, PartialEq)]
        pub struct $name;
        impl $crate::scenario::Scenario for $name {
            const ID: magma_schemas::ScenarioId = $id;
            type Setup = ();
            type Request = ();
            type World = ();
            type Goal = ();
            fn tools() -> Vec<magma_schemas::ToolSpec> { vec![] }
            fn attribute_names() -> &'static [&'static str] { &[] }
            fn rule_families() -> &'static [(&'static str, &'static str)] { &[] }
            fn perturbation_families() -> &'static [$crate::perturb::PerturbFamily] { &[] }
            fn entity_names(_: &()) -> Vec<String> { vec![] }
            fn init(_: &()) {}
            fn instruct(_: &mut (), _: &()) {}
            fn perturb(_: &mut (), _: &(), _: &mut $crate::rng::Rng) -> Vec<$crate::perturb::Perturbation> { vec![] }
            fn execute(_: &mut (), _: &(), _: &mut $crate::perturb::PerturbState, _: &$crate::interface::CanonCall, _: &$crate::interface::Interface) -> magma_schemas::Feedback { magma_schemas::Feedback::ok("") }
            fn valid_call(_: &(), _: &(), _: &$crate::perturb::PerturbState, _: &$crate::interface::CanonCall) -> bool { false }
            fn check(_: &(), _: &(), _: &str, _: &$crate::interface::Interface) -> $crate::scenario::GoalCheck { Default::default() }
            fn attributes(_: &(), _: &$crate::interface::Interface) -> serde_json::Map<String, serde_json::Value> { Default::default() }
            fn expert(_: &(), _: &(), _: &$crate::perturb::PerturbState) -> $crate::scenario::ExpertMove { $crate::scenario::ExpertMove::say("") }
            fn latent(_: &(), _: &()) -> serde_json::Value { serde_json::Value::Null }
            fn generate(_: &mut $crate::rng::Rng, _: &$crate::data::ScenarioData, _: &$crate::scenario::GenOptions) -> Result<((), Vec<$crate::scenario::Stage<()>>), $crate::data::DataError> { Ok(((), vec![])) }
            fn preset_names() -> &'static [&'static str] { &[] }
            fn preset(_: &str, _: &$crate::data::ScenarioData) -> Option<Result<((), Vec<$crate::scenario::Stage<()>>), $crate::data::DataError>> { None }
        }
    };
}
