//! Sorting: not yet written.
crate::stub_scenario!(Sorting, magma_schemas::ScenarioId::Sorting);
