SELECT run, collector, tasks, stages_planned, stages_reached, stages_completed, coverage
FROM stage_coverage ORDER BY run
