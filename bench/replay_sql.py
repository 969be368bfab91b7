"""`replay_state` in SQL against `magma replay state --json` run per node.

The SQL side is one `magma query` over every node of the run (process
start, planning, the log read once per task, each task's nodes replayed
sharing their paths, tasks in parallel), best of REPEATS; the peer is what
a user has without it: one `magma replay state --json` process per node,
over SAMPLE nodes spread evenly over the run. Also `replay_hash` over every
node (no chat rebuilt, no JSON).

Usage: replay_sql.py MAGMA_BIN LAKE RUN [SAMPLE [REPEATS]]
Prints one JSON object: rows and seconds of each side, rows per second of
wall and of CPU time (user + sys of the processes), and the ratios (SQL
rows/s over per-node rows/s).
"""
import json
import resource
import subprocess
import sys
import time

magma, lake, run = sys.argv[1], sys.argv[2], sys.argv[3]
sample = int(sys.argv[4]) if len(sys.argv) > 4 else 200
repeats = int(sys.argv[5]) if len(sys.argv) > 5 else 3


def query(sql):
    r = subprocess.run([magma, "query", "--lake", lake, "--format", "json", sql], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"magma query failed: {r.stderr}")
    return json.loads(r.stdout)


def cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def best(f):
    """Best wall time of REPEATS runs, and the CPU time (user + sys of the
    child processes) of that run."""
    runs = []
    for _ in range(repeats):
        c0, t0 = cpu(), time.perf_counter()
        f()
        runs.append((time.perf_counter() - t0, cpu() - c0))
    return min(runs)


nodes = [r["node"] for r in query(f"SELECT node FROM nodes WHERE run = '{run}' ORDER BY node")]
state_sql = f"SELECT SUM(length(replay_state(run, node))) AS bytes FROM nodes WHERE run = '{run}'"
hash_sql = f"SELECT COUNT(replay_hash(run, node)) AS n FROM nodes WHERE run = '{run}'"
sql_s, sql_cpu = best(lambda: query(state_sql))
bytes_out = query(state_sql)[0]["bytes"]
hash_s, hash_cpu = best(lambda: query(hash_sql))

picked = nodes[:: max(1, len(nodes) // sample)][:sample]


def per_node():
    for n in picked:
        r = subprocess.run(
            [magma, "replay", "state", "--lake", lake, "--run", run, "--node", str(n), "--json"],
            capture_output=True,
        )
        if r.returncode != 0:
            sys.exit(f"replay state {n} failed: {r.stderr}")


cli_s, cli_cpu = best(per_node)
out = {
    "rows": len(nodes),
    "state_bytes": bytes_out,
    "sql_s": sql_s,
    "sql_rows_per_s": len(nodes) / sql_s,
    "sql_rows_per_cpu_s": len(nodes) / sql_cpu,
    "hash_s": hash_s,
    "hash_rows_per_s": len(nodes) / hash_s,
    "cli_rows": len(picked),
    "cli_s": cli_s,
    "cli_rows_per_s": len(picked) / cli_s,
    "cli_rows_per_cpu_s": len(picked) / cli_cpu,
}
out["ratio"] = out["sql_rows_per_s"] / out["cli_rows_per_s"]
out["cpu_ratio"] = out["sql_rows_per_cpu_s"] / out["cli_rows_per_cpu_s"]
print(json.dumps(out))
