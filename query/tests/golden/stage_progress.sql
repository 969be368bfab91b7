SELECT run, task, scenario, block, stage, reached, completed
FROM stage_progress ORDER BY run, task, stage
