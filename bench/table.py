"""The table `bench/run.sh` prints: one row per comparison, ours against
its peer, measured side by side in the same run.

Criterion times are medians of its samples (`estimates.json`); `Ir` rows are
instructions counted by callgrind inside the compared functions alone, the
same whatever else the machine runs. Rows whose inputs are missing (not in
ROWS, or no valgrind) are left out.

Usage: table.py CRITERION_DIR RESULTS_DIR SCALE_BASE
"""
import json
import os
import sys

crit, res, scale_base = sys.argv[1], sys.argv[2], int(sys.argv[3])
# Only the rows this run measured: criterion keeps older groups' results.
want = set(os.environ.get("ROWS", "logging mcap metrics replay scale sqlreplay").split())


def median_s(group, name):
    row = {"campaign": "logging", "mcap_write": "mcap", "replay_depth18": "replay"}[group.split("/")[0]]
    if row not in want:
        return None
    p = os.path.join(crit, group.replace("/", "_"), name, "new", "estimates.json")
    if not os.path.exists(p):
        return None
    return json.load(open(p))["median"]["point_estimate"] / 1e9


def load(name):
    p = os.path.join(res, name)
    return json.load(open(p)) if os.path.exists(p) else None


def secs(s):
    return f"{s * 1e3:.2f} ms" if s < 1 else f"{s:.2f} s"


def giga(ir):
    return f"{ir / 1e9:.3f} GIr" if ir >= 1e8 else f"{ir / 1e6:.2f} MIr"


rows = []  # (comparison, size, ours, peer, ratio, target, met)

for plan, size in [("symbolic", "16 tasks, symbolic"), ("seven_scenarios", "7 tasks, all scenarios")]:
    g = f"campaign/{plan}"
    ours, peer = median_s(g, "lake_writer"), median_s(g, "events_discarded")
    if ours and peer:
        r = ours / peer
        rows.append((f"campaign: lake writer vs events discarded (s)", size, secs(ours), secs(peer), r, "<= 1.10", r <= 1.10))
    ir = load(f"ir-campaign-{plan}.json")
    if ir:
        r = ir["lake_writer"] / ir["events_discarded"]
        rows.append((f"campaign: lake writer vs events discarded (Ir)", size, giga(ir["lake_writer"]), giga(ir["events_discarded"]), r, "<= 1.10", r <= 1.10))

ours, peer = median_s("mcap_write", "lake_writer_encoded"), median_s("mcap_write", "raw_mcap_crate")
if ours and peer:
    r = peer / ours
    rows.append(("MCAP write throughput: lake writer / raw mcap", "70 rollout tasks", secs(ours), secs(peer), r, ">= 0.8", r >= 0.8))
    js = median_s("mcap_write", "lake_writer_with_json_encoding")
    if js:
        r = peer / js
        rows.append(("  the same, JSON encoding included (ours only)", "70 rollout tasks", secs(js), secs(peer), r, "(info)", None))

m = load("metrics.json")
if m:
    r = m["ratio"]
    rows.append(("magma metrics vs DuckDB, same SQL, same files", f"{m['transitions']:,} transitions", secs(m["magma_s"]), secs(m["duckdb_s"]), r, "<= 1.0", r <= 1.0))
    if "cpu_ratio" in m:
        r = m["cpu_ratio"]
        rows.append(("  the same, CPU time (user + sys)", f"{m['transitions']:,} transitions", secs(m["magma_cpu_s"]), secs(m["duckdb_cpu_s"]), r, "(info)", None))

for g in ["symbolic", "physics"]:
    grp = f"replay_depth18/{g}"
    cp, live, root = median_s(grp, "checkpoint"), median_s(grp, "live"), median_s(grp, "root")
    size = f"depth 18, {g}"
    if cp and live and root:
        rows.append(("replay from checkpoint vs live re-exec (s)", size, secs(cp), secs(live), cp / live, "<= 1.2", cp / live <= 1.2))
        rows.append(("replay from root / replay from checkpoint (s)", size, secs(cp), secs(root), root / cp, ">= 20", root / cp >= 20))
    ir = load(f"ir-replay-{g}.json")
    if ir:
        a, b, c = ir["checkpoint"], ir["live"], ir["root"]
        rows.append(("replay from checkpoint vs live re-exec (Ir)", size, giga(a), giga(b), a / b, "<= 1.2", a / b <= 1.2))
        rows.append(("replay from root / replay from checkpoint (Ir)", size, giga(a), giga(c), c / a, ">= 20", c / a >= 20))

q = load("sqlreplay.json")
if q:
    size = f"{q['rows']:,} nodes"
    per_s = lambda x: f"{x:,.0f}/s"
    r = q["ratio"]
    rows.append(("replay_state in SQL vs replay state per node (rows/s)", size, per_s(q["sql_rows_per_s"]), per_s(q["cli_rows_per_s"]), r, ">= 10", r >= 10))
    r = q["cpu_ratio"]
    rows.append(("  the same, rows per CPU second", size, per_s(q["sql_rows_per_cpu_s"]), per_s(q["cli_rows_per_cpu_s"]), r, "(info)", None))
    r = q["hash_rows_per_s"] / q["cli_rows_per_s"]
    rows.append(("  replay_hash in SQL (rows/s)", size, per_s(q["hash_rows_per_s"]), per_s(q["cli_rows_per_s"]), r, "(info)", None))

scale = {}
for mult in [1, 10, 100]:
    t = load(f"scale-{mult}.time")
    if t:
        line = open(os.path.join(res, f"scale-{mult}.out")).read()
        t["transitions"] = int(line.split(" transitions")[0].split()[-1])
        scale[mult] = t
for lo, hi in [(1, 10), (10, 100)]:
    if lo in scale and hi in scale:
        a, b = scale[lo], scale[hi]
        size = f"{4 * scale_base * hi} vs {4 * scale_base * lo} tasks"
        cpu = lambda t: t["user_s"] + t["sys_s"]
        r = cpu(b) / cpu(a)
        rows.append((f"scale {hi}x / {lo}x tasks: CPU time", size, secs(cpu(b)), secs(cpu(a)), r, f"<= {hi // lo * 1.05:g}", r <= hi / lo * 1.05))
        r = b["wall_s"] / a["wall_s"]
        rows.append((f"scale {hi}x / {lo}x tasks: wall time", size, secs(b["wall_s"]), secs(a["wall_s"]), r, f"<= {hi // lo * 1.05:g}", r <= hi / lo * 1.05))
        r = b["rss_kib"] / a["rss_kib"]
        rows.append((f"scale {hi}x / {lo}x tasks: peak RSS", size, f"{b['rss_kib'] / 1024:.0f} MiB", f"{a['rss_kib'] / 1024:.0f} MiB", r, "flat (~1)", r <= 1.25))
        t = b["transitions"] / a["transitions"]
        rows.append((f"scale {hi}x / {lo}x tasks: transitions", size, f"{b['transitions']:,}", f"{a['transitions']:,}", t, "(info)", None))
        per = lambda x: cpu(x) / x["transitions"] * 1e6
        r = per(b) / per(a)
        rows.append((f"scale {hi}x / {lo}x tasks: CPU per transition", size, f"{per(b):.0f} us", f"{per(a):.0f} us", r, "<= 1.05", r <= 1.05))

w = max(len(r[0]) for r in rows) if rows else 40
print(f"{'comparison':<{w}} {'size':>26} {'ours':>12} {'peer':>12} {'ratio':>7}  {'target':<9} met")
for name, size, ours, peer, ratio, target, met in rows:
    mark = "" if met is None else ("yes" if met else "NO")
    print(f"{name:<{w}} {size:>26} {ours:>12} {peer:>12} {ratio:>7.2f}  {target:<9} {mark}")
