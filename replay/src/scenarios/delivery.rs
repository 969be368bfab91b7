//! Delivery: not yet written.
crate::stub_scenario!(Delivery, magma_schemas::ScenarioId::Delivery);
