-- subtree_success: the paper's Eq. (subtree success), per state and action.
--
-- A state s is a node; an action a evaluated from s is a transition out of
-- it, whatever its origin (policy sample, coach correction or recovery,
-- retry, repair). R(s, a) are the rollouts of the transition's stage that
-- pass through the edge s -> child (table rollout_edges); a rollout runs
-- from the stage's first state to the leaf where the stage closed, so these
-- are exactly the descendant continuations of a within stage j, and
--   succ = successes / rollouts          (NULL when no rollout passed).
-- The world is deterministic and the stage's perturbations are fixed, so
-- the same action from the same state reaches the same state: transitions
-- from one node with the same parsed action (kind, text, tool name,
-- canonical arguments; the raw text for malformed output) are one action,
-- their rollouts are pooled, and the smallest child id stands for them
-- (`child`, with `children` counting the merged transitions).
WITH edge AS (
    SELECT e.run, e.node, e.child,
           COUNT(*) AS rollouts,
           SUM(CASE WHEN r.success THEN 1 ELSE 0 END) AS successes
    FROM rollout_edges e
    JOIN rollouts r ON r.run = e.run AND r.rollout = e.rollout
    GROUP BY e.run, e.node, e.child
),
action AS (
    SELECT t.run, t.task, t.stage, t.step, t.node, t.child, n.origin,
           t.action_kind, t.text, t.tool_name, t.tool_arguments,
           CASE WHEN t.action_kind = 'malformed' THEN t.raw END AS malformed_raw,
           COALESCE(e.rollouts, 0) AS rollouts,
           COALESCE(e.successes, 0) AS successes
    FROM transitions t
    JOIN nodes n ON n.run = t.run AND n.node = t.child
    LEFT JOIN edge e ON e.run = t.run AND e.node = t.node AND e.child = t.child
),
pooled AS (
    SELECT run, node, action_kind, text, tool_name, tool_arguments, malformed_raw,
           MIN(child) AS child,
           COUNT(*) AS children,
           SUM(rollouts) AS rollouts,
           SUM(successes) AS successes
    FROM action
    GROUP BY run, node, action_kind, text, tool_name, tool_arguments, malformed_raw
)
SELECT a.run, a.task, a.stage, a.step, p.node, p.child, a.origin, p.children,
       p.rollouts, p.successes,
       CASE WHEN p.rollouts > 0 THEN CAST(p.successes AS DOUBLE) / CAST(p.rollouts AS DOUBLE) END AS succ,
       a.action_kind, a.text, a.tool_name, a.tool_arguments
FROM pooled p
JOIN action a ON a.run = p.run AND a.child = p.child
