//! Laundry: not yet written.
crate::stub_scenario!(Laundry, magma_schemas::ScenarioId::Laundry);
