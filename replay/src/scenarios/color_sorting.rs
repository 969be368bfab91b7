//! ColorSorting: not yet written.
crate::stub_scenario!(ColorSorting, magma_schemas::ScenarioId::ColorSorting);
