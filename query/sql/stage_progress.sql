-- stage_progress: how far each task of each run got, one row per planned stage.
--
-- A task plans the stages 0 .. stages - 1 (tasks.stages); a collector that
-- cannot complete a subgoal does not receive the task's later ones, but
-- they stay planned. A stage is reached when it started (a stage_started
-- event), completed when one of its rollouts succeeded. `stage_coverage`
-- is this view summed per run; `magma report` draws it per scenario and
-- stage index.
WITH planned AS (
    SELECT run, task, scenario, block, CAST(unnest(range(0, stages)) AS INT) AS stage FROM tasks
),
reached AS (
    SELECT DISTINCT run, task, stage FROM stages
),
completed AS (
    SELECT DISTINCT run, task, stage FROM rollouts WHERE success
)
SELECT p.run, p.task, p.scenario, p.block, p.stage,
       s.stage IS NOT NULL AS reached,
       c.stage IS NOT NULL AS completed
FROM planned p
LEFT JOIN reached s ON s.run = p.run AND s.task = p.task AND s.stage = p.stage
LEFT JOIN completed c ON c.run = p.run AND c.task = p.task AND c.stage = p.stage
