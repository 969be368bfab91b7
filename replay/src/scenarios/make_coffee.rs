//! MakeCoffee: not yet written.
crate::stub_scenario!(MakeCoffee, magma_schemas::ScenarioId::MakeCoffee);
