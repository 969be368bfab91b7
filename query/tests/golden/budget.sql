SELECT run, collector, resource, role, model, value, prompt_tokens, completion_tokens
FROM budget WHERE run = 'mg' ORDER BY resource, role, model
