-- stage_coverage: how far each run progressed through its plan.
--
-- stages_planned sums the stages of every task the run logged; reached and
-- completed count the planned stages that `stage_progress` marks so (a
-- stage is reached when it started, completed when one of its rollouts
-- succeeded).
--   coverage = stages_reached / stages_planned
WITH planned AS (
    SELECT run, COUNT(*) AS tasks FROM tasks GROUP BY run
),
progress AS (
    SELECT run, COUNT(*) AS stages_planned,
           SUM(CASE WHEN reached THEN 1 ELSE 0 END) AS stages_reached,
           SUM(CASE WHEN completed THEN 1 ELSE 0 END) AS stages_completed
    FROM stage_progress GROUP BY run
)
SELECT r.run, r.collector, r.policy, r.coach, r.seed,
       COALESCE(p.tasks, 0) AS tasks,
       COALESCE(s.stages_planned, 0) AS stages_planned,
       COALESCE(s.stages_reached, 0) AS stages_reached,
       COALESCE(s.stages_completed, 0) AS stages_completed,
       CASE WHEN s.stages_planned > 0
            THEN CAST(s.stages_reached AS DOUBLE) / CAST(s.stages_planned AS DOUBLE) END AS coverage
FROM runs r
LEFT JOIN planned p ON p.run = r.run
LEFT JOIN progress s ON s.run = r.run
