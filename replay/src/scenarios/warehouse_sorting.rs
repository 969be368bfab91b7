//! WarehouseSorting: not yet written.
crate::stub_scenario!(WarehouseSorting, magma_schemas::ScenarioId::WarehouseSorting);
