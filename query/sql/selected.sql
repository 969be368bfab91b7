-- selected: the dataset D_MAGMA (paper Eq. suc), one row per reached state.
--
-- source = 'validated': for each state the action with the highest subtree
-- success, kept only when succ > 0. Ties are broken by more rollouts (more
-- evidence), then by the smallest child id (the action evaluated first);
-- the origin never breaks a tie, so coach answers are not privileged.
--
-- source = 'label': the two collectors that keep unvalidated supervision.
-- `no-reexec` keeps the coach's candidates as labels without executing
-- them; `autotraj` keeps its one post-hoc repair of a failed expert
-- trajectory (the corrected remainder: its first action, the correction
-- candidate, and the later ones, `repair_steps`) together with that
-- trajectory's steps before the diagnosed step. A label never replaces a validated selection of the same state, and
-- of several labels at one state the earliest (smallest intervention, then
-- correction before recovery, then the smallest child) is kept. A label's
-- `child` is the logged transition it came from (the autotraj prefix) or
-- NULL (an unexecuted candidate, whose action is `label_action`).
WITH label_runs AS (
    SELECT run, collector FROM runs WHERE collector IN ('no-reexec', 'autotraj')
),
candidate AS (
    SELECT i.run, i.task, i.stage, i.intervention, 0 AS kind_order, i.correction_node AS node,
           'coach_correction' AS origin, i.correction_action AS label_action
    FROM interventions i JOIN label_runs l ON l.run = i.run
    WHERE i.correction_node IS NOT NULL AND i.correction_child IS NULL
    UNION ALL
    SELECT i.run, i.task, i.stage, i.intervention, 1 AS kind_order, i.recovery_node AS node,
           'coach_recovery' AS origin, i.recovery_action AS label_action
    FROM interventions i JOIN label_runs l ON l.run = i.run
    WHERE i.recovery_node IS NOT NULL AND i.recovery_child IS NULL
),
label AS (
    SELECT c.run, c.task, c.stage, c.intervention, c.kind_order, c.node,
           CAST(NULL AS BIGINT) AS child, c.origin, c.label_action
    FROM candidate c
    UNION ALL
    -- The autotraj prefix: steps of the repaired trajectory's stage before l.
    SELECT i.run, i.task, i.stage, i.intervention, -1 AS kind_order, t.node,
           t.child, n.origin, CAST(NULL AS VARCHAR) AS label_action
    FROM interventions i
    JOIN label_runs l ON l.run = i.run AND l.collector = 'autotraj'
    JOIN rollouts r ON r.run = i.run AND r.leaf = i.leaf AND r.stage = i.stage
    JOIN rollout_edges e ON e.run = r.run AND e.rollout = r.rollout
    JOIN transitions t ON t.run = e.run AND t.node = e.node AND t.child = e.child
    JOIN nodes n ON n.run = t.run AND n.node = t.child
    WHERE t.step < i.diagnosed_step
),
-- Every candidate row of a state, validated actions first (source_order 0)
-- in their order, then labels in theirs. Within validated rows
-- `intervention` and `kind_order` are NULL alike, within labels `succ` and
-- `rollouts` are, so one ordering ranks both, and it is total (a state's
-- validated rows differ in `child`, its labels in intervention and kind).
-- The first row of a state in that order is its selection. One ordering
-- over one union reads `subtree_success` once.
pick AS (
    SELECT s.run, s.task, s.stage, s.node, s.child, s.origin, 'validated' AS source,
           s.rollouts, s.successes, s.succ,
           CAST(NULL AS BIGINT) AS intervention, CAST(NULL AS VARCHAR) AS label_action,
           0 AS source_order, CAST(NULL AS BIGINT) AS kind_order
    FROM subtree_success s
    WHERE s.succ > 0
    UNION ALL
    SELECT l.run, l.task, l.stage, l.node, l.child, l.origin, 'label' AS source,
           CAST(NULL AS BIGINT) AS rollouts, CAST(NULL AS BIGINT) AS successes, CAST(NULL AS DOUBLE) AS succ,
           l.intervention, l.label_action,
           1 AS source_order, l.kind_order
    FROM label l
),
-- A row is first of its state when the row before it in the global order
-- belongs to another state. (`ROW_NUMBER() OVER (PARTITION BY run, node
-- ...)` says the same, but DataFusion 56 keeps state per window partition,
-- and a run has millions of states: 13.6 s of 42 on a 10M-transition lake,
-- against 3 s for this single ordered pass.)
ranked AS (
    SELECT p.*,
           LAG(p.run) OVER (ORDER BY p.run, p.node, p.source_order, p.succ DESC, p.rollouts DESC,
                                     p.intervention, p.kind_order, p.child) AS prev_run,
           LAG(p.node) OVER (ORDER BY p.run, p.node, p.source_order, p.succ DESC, p.rollouts DESC,
                                      p.intervention, p.kind_order, p.child) AS prev_node
    FROM pick p
)
SELECT run, task, stage, node, child, origin, source, rollouts, successes, succ, intervention, label_action,
       CAST(NULL AS INT) AS repair_position
FROM ranked
WHERE prev_node IS NULL OR prev_node <> node OR prev_run <> run
UNION ALL
-- The rest of an autotraj repair: each later action of the corrected
-- remainder is a label for a state the simulator never reached, so it
-- competes with nothing; `node` is the logged state the remainder starts
-- from and `repair_position` its place in the remainder (its chat is the
-- repair step's `prompt` after the chat at `node`).
SELECT r.run, r.task, r.stage, r.node, CAST(NULL AS BIGINT) AS child, 'repair' AS origin, 'label' AS source,
       CAST(NULL AS BIGINT) AS rollouts, CAST(NULL AS BIGINT) AS successes, CAST(NULL AS DOUBLE) AS succ,
       r.intervention, r.action AS label_action, r.position AS repair_position
FROM repair_steps r
