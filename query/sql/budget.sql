-- budget: what each run spent and what it yielded, one row per resource.
--
--   resource = 'model_calls'       value = calls, per (role, model)
--   resource = 'transitions'       value = simulator transitions
--   resource = 'positive_examples' value = rows of `selected`
-- Token counts are summed where the model reported them (NULL otherwise).
SELECT m.run, r.collector, 'model_calls' AS resource, m.role, m.model,
       COUNT(*) AS value,
       SUM(m.prompt_tokens) AS prompt_tokens, SUM(m.completion_tokens) AS completion_tokens
FROM model_calls m JOIN runs r ON r.run = m.run
GROUP BY m.run, r.collector, m.role, m.model
UNION ALL
SELECT r.run, r.collector, 'transitions' AS resource, CAST(NULL AS VARCHAR) AS role, CAST(NULL AS VARCHAR) AS model,
       COALESCE(t.n, 0) AS value,
       CAST(NULL AS BIGINT) AS prompt_tokens, CAST(NULL AS BIGINT) AS completion_tokens
FROM runs r LEFT JOIN (SELECT run, COUNT(*) AS n FROM transitions GROUP BY run) t ON t.run = r.run
UNION ALL
SELECT r.run, r.collector, 'positive_examples' AS resource, CAST(NULL AS VARCHAR) AS role, CAST(NULL AS VARCHAR) AS model,
       COALESCE(s.n, 0) AS value,
       CAST(NULL AS BIGINT) AS prompt_tokens, CAST(NULL AS BIGINT) AS completion_tokens
FROM runs r LEFT JOIN (SELECT run, COUNT(*) AS n FROM selected GROUP BY run) s ON s.run = r.run
