-- stage_coverage: how far each run progressed through its plan.
--
-- stages_planned sums the stages of every task the run logged (a collector
-- that cannot complete a subgoal does not receive the task's later ones,
-- but they stay planned); a stage is reached when it started (a
-- stage_started event), completed when one of its rollouts succeeded.
--   coverage = stages_reached / stages_planned
WITH planned AS (
    SELECT run, COUNT(*) AS tasks, SUM(stages) AS stages_planned FROM tasks GROUP BY run
),
reached AS (
    SELECT run, COUNT(*) AS stages_reached
    FROM (SELECT DISTINCT run, task, stage FROM stages) s
    GROUP BY run
),
completed AS (
    SELECT run, COUNT(*) AS stages_completed
    FROM (SELECT DISTINCT run, task, stage FROM rollouts WHERE success) c
    GROUP BY run
)
SELECT r.run, r.collector, r.policy, r.coach, r.seed,
       COALESCE(p.tasks, 0) AS tasks,
       COALESCE(p.stages_planned, 0) AS stages_planned,
       COALESCE(s.stages_reached, 0) AS stages_reached,
       COALESCE(c.stages_completed, 0) AS stages_completed,
       CASE WHEN p.stages_planned > 0
            THEN CAST(COALESCE(s.stages_reached, 0) AS DOUBLE) / CAST(p.stages_planned AS DOUBLE) END AS coverage
FROM runs r
LEFT JOIN planned p ON p.run = r.run
LEFT JOIN reached s ON s.run = r.run
LEFT JOIN completed c ON c.run = r.run
