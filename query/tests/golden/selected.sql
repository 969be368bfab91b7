SELECT run, task, stage, node, child, origin, source, rollouts, successes, succ, intervention, label_action
FROM selected ORDER BY run, node
