"""Recomputes subtree success and selection from a lake's raw Parquet
tables with DuckDB, in SQL of its own (struct keys, arg_max), and prints
them as JSON for the Rust test to compare with the DataFusion views.

Usage: crosscheck_selection.py LAKE
"""
import json
import sys

import duckdb

lake = sys.argv[1]
con = duckdb.connect()
for table in ["transitions", "nodes", "rollouts", "rollout_edges"]:
    con.execute(
        f"CREATE VIEW {table} AS SELECT * FROM read_parquet('{lake}/tables/{table}/*/*.parquet', hive_partitioning = true)"
    )

# Per edge: how many of the stage's rollouts pass through it, how many succeed.
con.execute("""
CREATE VIEW through AS
SELECT e.run, e.node, e.child, count(*) AS n, count(*) FILTER (WHERE r.success) AS ok
FROM rollout_edges e JOIN rollouts r USING (run, rollout)
GROUP BY ALL
""")
# An action is its parsed content; malformed output is its raw text.
con.execute("""
CREATE VIEW per_action AS
SELECT t.run, t.node,
       struct_pack(k := t.action_kind, x := t.text, f := t.tool_name, a := t.tool_arguments,
                   m := CASE WHEN t.action_kind = 'malformed' THEN t.raw END) AS action,
       min(t.child) AS child, count(*) AS children,
       sum(coalesce(th.n, 0)) AS rollouts, sum(coalesce(th.ok, 0)) AS successes
FROM transitions t LEFT JOIN through th USING (run, node, child)
GROUP BY ALL
""")
subtree = con.execute("""
SELECT run, node, child, children, rollouts::BIGINT, successes::BIGINT,
       CASE WHEN rollouts > 0 THEN successes::DOUBLE / rollouts END AS succ
FROM per_action ORDER BY run, node, child
""").fetchall()
# The best action per state: highest succ, then most rollouts, then the
# smallest child; only states whose best succ is positive.
selected = con.execute("""
SELECT run, node, arg_max(child, (successes::DOUBLE / rollouts, rollouts, -child)) AS child
FROM per_action WHERE rollouts > 0
GROUP BY run, node
HAVING max(successes::DOUBLE / rollouts) > 0
ORDER BY run, node
""").fetchall()
json.dump({"subtree": [list(r) for r in subtree], "selected": [list(r) for r in selected]}, sys.stdout)
