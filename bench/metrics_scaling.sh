#!/usr/bin/env bash
# `magma metrics` against DuckDB on the same files at three lake sizes
# (about 1M, 3M and 10M transitions: magma-gen over bench/plans/symbolic.toml
# with 4,800, 14,000 and 48,000 tasks per block, 256-task batches): wall
# time (best of 3, engines alternated), CPU time and peak RSS, one row per
# size. The lakes are generated once into the bench cache (bench/run.sh) and
# kept; a lake of another format is never reused. See ARCHITECTURE.md,
# "Toward a billion transitions".
#
#   bash bench/metrics_scaling.sh [TASKS_PER_BLOCK ...]
set -euo pipefail
cd "$(dirname "$0")/.."
cache="${HOME:-/root}/.cache/magma-lake/bench"
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(4800 14000 48000)
for n in "${sizes[@]}"; do
  ROWS=metrics BATCH_TASKS=256 bash bench/run.sh "$n" >&2
  cp "$cache/results/metrics.json" "$cache/scaling-$n.json"
done
python3 - "$cache" "${sizes[@]}" <<'PY'
import json, sys
cache, sizes = sys.argv[1], sys.argv[2:]
print(f"{'transitions':>12} {'magma s':>8} {'duckdb s':>8} {'ratio':>6} {'cpu ratio':>9} {'magma MiB':>9} {'duckdb MiB':>10} {'(less py)':>9}")
for n in sizes:
    m = json.load(open(f"{cache}/scaling-{n}.json"))
    print(f"{m['transitions']:>12,} {m['magma_s']:>8.2f} {m['duckdb_s']:>8.2f} {m['ratio']:>6.2f} {m['cpu_ratio']:>9.2f}"
          f" {m['magma_rss_mib']:>9.0f} {m['duckdb_rss_mib']:>10.0f} {m['duckdb_rss_less_interpreter_mib']:>9.0f}")
PY
