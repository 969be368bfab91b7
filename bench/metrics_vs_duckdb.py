"""`magma metrics` against DuckDB running the same SQL on the same files.

DuckDB gets the lake's tables as views over `read_parquet(...,
hive_partitioning = true)` (a table with no file as the empty view `magma
lake views --lake` prints), then the project's own view files
(`query/sql/*.sql`, unchanged), then the three queries `magma metrics`
runs (stage_coverage, budget, proposals). Both sides are timed end to end
from a warm page cache, best of N: `magma metrics` as a process (startup,
listing, planning and execution), DuckDB in-process (view creation and
execution, not the Python import).

Peak memory: each engine once more in a child process of its own, under
`/usr/bin/time -f %M` (maximum resident set size): `magma metrics`, and a
Python process that imports DuckDB and runs the same views and queries;
DuckDB's figure is also given less a child that only imports DuckDB and
connects (the interpreter's own share).

Usage: metrics_vs_duckdb.py MAGMA_BIN LAKE [REPEATS [SQL_DIR]]
Prints one JSON object: seconds per engine and the ratio magma / duckdb,
CPU seconds, and peak RSS in MiB.
SQL_DIR (default: the project's query/sql) holds the view files DuckDB
runs, e.g. an older revision's (`git show REV:query/sql/NAME.sql`), to
check that a change of the views did not make them slower for DuckDB.
"""
import json
import os
import resource
import subprocess
import sys
import time

import duckdb

magma, lake = sys.argv[1], sys.argv[2]
repeats = int(sys.argv[3]) if len(sys.argv) > 3 else 3
root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sql_dir = sys.argv[4] if len(sys.argv) > 4 else os.path.join(root, "query", "sql")
TABLES = ["runs", "tasks", "stages", "nodes", "transitions", "model_calls", "interventions", "rollouts", "rollout_edges",
          "repair_steps"]
QUERIES = ["SELECT * FROM stage_coverage", "SELECT * FROM budget", "SELECT * FROM proposals"]


def cpu(who):
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def setup_statements():
    """DuckDB's views of the lake: each table over its Parquet files, a table
    with no file (a magma-gen run has no `repair_steps`) as the empty view
    `magma lake views --lake` prints for it, then the project's view files."""
    printed = json.loads(subprocess.run([magma, "lake", "views", "--lake", lake, "--json"],
                                        capture_output=True, text=True, check=True).stdout)
    empty = {v["name"]: v["sql"] for v in printed}
    out = []
    for t in TABLES:
        folder = os.path.join(lake, "tables", t)
        if os.path.isdir(folder) and any(os.scandir(folder)):
            out.append(f"CREATE VIEW {t} AS SELECT * FROM read_parquet('{folder}/*/*.parquet', hive_partitioning = true)")
        else:
            out.append(empty[t])
    # The views in the order they build on each other, as printed.
    for v in (v["name"] for v in printed if v["name"] not in TABLES):
        out.append(f"CREATE VIEW {v} AS " + open(os.path.join(sql_dir, f"{v}.sql")).read())
    return out


SETUP = setup_statements()


def duck_once():
    c0 = cpu(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    con = duckdb.connect()
    con.execute(f"SET threads = {os.cpu_count()}")
    for stmt in SETUP:
        con.execute(stmt)
    out = [con.execute(q).fetchall() for q in QUERIES]
    duck_cpu.append(cpu(resource.RUSAGE_SELF) - c0)
    return time.perf_counter() - t0, out


def peak_rss_mib(cmd):
    """The maximum resident set size of `cmd`, run alone, in MiB."""
    r = subprocess.run(["/usr/bin/time", "-f", "%M"] + cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{cmd[0]} failed: {r.stderr}")
    return int(r.stderr.strip().splitlines()[-1]) / 1024


DUCK_CHILD = """
import json, os, sys, duckdb
setup, queries, run = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3] == "1"
con = duckdb.connect()
con.execute(f"SET threads = {os.cpu_count()}")
if run:
    for stmt in setup:
        con.execute(stmt)
    for q in queries:
        con.execute(q).fetchall()
"""


def magma_once():
    c0 = cpu(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([magma, "metrics", "--lake", lake], capture_output=True, text=True)
    dt = time.perf_counter() - t0
    magma_cpu.append(cpu(resource.RUSAGE_CHILDREN) - c0)
    if r.returncode != 0:
        sys.exit(f"magma metrics failed: {r.stderr}")
    return dt, r.stdout


magma_cpu, duck_cpu = [], []
duck_once()  # warm the page cache for both
# Alternate the engines so that load on a shared machine hits both alike.
magma_times, duck_runs = [], []
for _ in range(repeats):
    magma_times.append(magma_once()[0])
    duck_runs.append(duck_once())
duck_times = [t for t, _ in duck_runs]
# The same positive-example counts on both sides: the engines agree.
ours = subprocess.run(
    [magma, "query", "--lake", lake, "--format", "json", "SELECT run, value FROM budget WHERE resource = 'positive_examples' ORDER BY run"],
    capture_output=True, text=True, check=True,
).stdout
theirs = sorted((r[0], r[5]) for r in duck_runs[0][1][1] if r[2] == "positive_examples")
assert [(x["run"], x["value"]) for x in json.loads(ours)] == theirs, (ours, theirs)
transitions = duckdb.connect().execute(
    f"SELECT COUNT(*) FROM read_parquet('{lake}/tables/transitions/*/*.parquet')"
).fetchall()[0][0]
magma_rss = peak_rss_mib([magma, "metrics", "--lake", lake])
duck_rss = peak_rss_mib([sys.executable, "-c", DUCK_CHILD, json.dumps(SETUP), json.dumps(QUERIES), "1"])
duck_base = peak_rss_mib([sys.executable, "-c", DUCK_CHILD, json.dumps(SETUP), json.dumps(QUERIES), "0"])
print(json.dumps({
    "transitions": transitions,
    "magma_s": min(magma_times),
    "duckdb_s": min(duck_times),
    "ratio": min(magma_times) / min(duck_times),
    # CPU seconds (user + system) of the same runs, best of N: on a shared
    # machine these move less than wall time.
    "magma_cpu_s": min(magma_cpu),
    "duckdb_cpu_s": min(duck_cpu[1:]),
    "cpu_ratio": min(magma_cpu) / min(duck_cpu[1:]),
    # Peak resident memory, MiB: ours, DuckDB's child process, and that
    # process less the interpreter with DuckDB imported and connected.
    "magma_rss_mib": round(magma_rss, 1),
    "duckdb_rss_mib": round(duck_rss, 1),
    "duckdb_rss_less_interpreter_mib": round(duck_rss - duck_base, 1),
}))
