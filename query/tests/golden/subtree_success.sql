SELECT run, task, stage, step, node, child, origin, children, rollouts, successes, succ,
       action_kind, text, tool_name, tool_arguments
FROM subtree_success WHERE run = 'mg' ORDER BY node, child
