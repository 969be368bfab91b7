#!/usr/bin/env bash
# Benchmarks with peers side by side, in one run, printed as one table of
# ratios. Builds in release (CARGO_TARGET_DIR defaults to a cache outside
# the clone), generates the benchmark lakes once into the cache, and runs
# each comparison on the same files. See BENCHMARKS.md.
#
#   bash bench/run.sh [TASKS_PER_BLOCK]     (default 2500: ~520k transitions,
#                                          about 52 per task; 48000 gives ~10M)
#
# Environment:
#   MAGMA_BIN=PATH     use this release `magma` binary instead of building one
#   BATCH_TASKS=N      tasks per batch of the metrics lake (default 256: a
#                      long campaign's files, not 8-task crash units)
#   SCALE_BASE=N       tasks per block of the 1x scale run (default 5; 10x and
#                      100x follow)
#   ROWS="..."         the rows to run, of: logging mcap metrics replay scale
#                      sqlreplay (default: all)
#   SQLREPLAY_TASKS=N  tasks of the sqlreplay lake (default 70: magma-gen
#                      over all seven scenarios, B = 2: about 4,400 nodes)
#   CALLGRIND=0        skip the instruction counts (valgrind) of the logging
#                      and replay rows
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${HOME:-/root}/.cache/magma-lake/target-release}"
cache="${HOME:-/root}/.cache/magma-lake/bench"
mkdir -p "$cache"
per_block="${1:-2500}"
batch_tasks="${BATCH_TASKS:-256}"
scale_base="${SCALE_BASE:-5}"
rows="${ROWS:-logging mcap metrics replay scale sqlreplay}"
out="$cache/results"
rm -rf "$out"
mkdir -p "$out"
want() { [[ " $rows " == *" $1 "* ]]; }

if want metrics || want sqlreplay; then
  if [ -n "${MAGMA_BIN:-}" ]; then
    magma="$MAGMA_BIN"
  else
    cargo build --release --quiet --bin magma
    magma="$CARGO_TARGET_DIR/release/magma"
  fi
fi

# The criterion benches and the scale generator, built in one cargo call
# (one feature resolution, so nothing builds twice); bench_exe prints the
# path of one bench's executable.
if want logging || want mcap || want replay || want scale; then
  cargo bench --quiet -p magma-collect -p magma-replay --no-run --message-format=json > "$out/build.json"
  cargo build --release --quiet -p magma-collect -p magma-replay --example scale_gen
fi
bench_exe() {
  python3 -c 'import json, sys
for l in open(sys.argv[1]):
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == sys.argv[2]:
        print(m["executable"])' "$out/build.json" "$1"
}

# Instructions executed inside the functions matching $2 when bench $1 runs
# each benchmark once (criterion's --test mode), filtered to $3.
instructions() {
  local f="$out/callgrind.$$"
  valgrind --tool=callgrind --callgrind-out-file="$f" --collect-atstart=no --toggle-collect="$2" \
    "$1" --test "$3" >/dev/null 2>&1
  callgrind_annotate "$f" 2>/dev/null | awk '/PROGRAM TOTALS/ { gsub(",", "", $1); print $1 }'
  rm -f "$f"
}
callgrind=0
if [ "${CALLGRIND:-1}" != 0 ] && command -v valgrind >/dev/null && command -v callgrind_annotate >/dev/null; then
  callgrind=1
fi

# Criterion benches: each compares its variants within one process.
if want logging; then
  exe=$(bench_exe campaign)
  "$exe" --bench >&2
  if [ $callgrind = 1 ]; then
    for plan in symbolic seven_scenarios; do
      echo "{\"lake_writer\": $(instructions "$exe" '*variant_lake*' "campaign/$plan/lake_writer"), \"events_discarded\": $(instructions "$exe" '*variant_discard*' "campaign/$plan/events_discarded")}" \
        > "$out/ir-campaign-$plan.json"
    done
  fi
fi
if want mcap; then
  "$(bench_exe mcap_write)" --bench >&2
fi
if want replay; then
  exe=$(bench_exe checkpoint)
  "$exe" --bench >&2
  if [ $callgrind = 1 ]; then
    for g in symbolic physics; do
      f="replay_depth18/$g"
      echo "{\"checkpoint\": $(instructions "$exe" '*variant_checkpoint*' "$f/checkpoint"), \"live\": $(instructions "$exe" '*variant_live*' "$f/live"), \"root\": $(instructions "$exe" '*variant_root*' "$f/root")}" \
        > "$out/ir-replay-$g.json"
    done
  fi
fi

if want metrics; then
  # Python with DuckDB, pinned as the tests pin it.
  reqs=tests/python/requirements.txt
  tag=$(sha256sum "$reqs" | cut -c1-12)
  venv="$cache/pyenv-$tag"
  if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$reqs"
  fi

  # The lake: magma-gen over the symbolic plan, TASKS_PER_BLOCK tasks per
  # block, BATCH_TASKS tasks per batch (so per Parquet file of each table),
  # in this build's lake format (a lake of another is never reused).
  format=$(sed -n 's/^pub const FORMAT_VERSION: u32 = \([0-9]*\);/\1/p' schemas/src/lib.rs)
  lake="$cache/lake-symbolic-v$format-$per_block-b$batch_tasks"
  if [ ! -f "$lake/.complete" ]; then
    rm -rf "$lake"
    plan="$cache/plan-$per_block.toml"
    sed "s/^tasks = .*/tasks = $per_block/" bench/plans/symbolic.toml > "$plan"
    echo "generating $lake ..." >&2
    /usr/bin/time -f "generated in %e s, peak RSS %M KiB" \
      "$magma" gen --lake "$lake" --run mg --collector magma-gen --plan "$plan" \
      --batch-tasks "$batch_tasks" --jobs "$(nproc)" >&2
    touch "$lake/.complete"
  fi

  "$venv/bin/python" bench/metrics_vs_duckdb.py "$magma" "$lake" 3 > "$out/metrics.json"
fi

# SQL replay: `replay_state(run, node)` over every node of a magma-gen run
# in one query, against `magma replay state --json` once per node.
if want sqlreplay; then
  format=$(sed -n 's/^pub const FORMAT_VERSION: u32 = \([0-9]*\);/\1/p' schemas/src/lib.rs)
  sq_tasks="${SQLREPLAY_TASKS:-70}"
  lake="$cache/lake-sqlreplay-v$format-$sq_tasks"
  if [ ! -f "$lake/.complete" ]; then
    rm -rf "$lake"
    "$magma" gen --lake "$lake" --run mg --collector magma-gen --branching 2 --tasks "$sq_tasks" --seed 1 \
      --jobs "$(nproc)" >&2
    touch "$lake/.complete"
  fi
  python3 bench/replay_sql.py "$magma" "$lake" mg 200 3 > "$out/sqlreplay.json"
fi

# Scale: the same plan at 1x, 10x and 100x the tasks, on one worker (so
# the time is CPU, not how well batches fill the cores), each into a fresh
# lake, with wall time, CPU time and peak RSS from /usr/bin/time. The
# generator is `magma gen`'s own `run_collection` in an example binary,
# which builds without DataFusion.
if want scale; then
  gen="$CARGO_TARGET_DIR/release/examples/scale_gen"
  for mult in 1 10 100; do
    n=$((scale_base * mult))
    plan="$cache/scale-plan-$n.toml"
    lake="$cache/scale-lake-$n"
    sed "s/^tasks = .*/tasks = $n/" bench/plans/symbolic.toml > "$plan"
    rm -rf "$lake"
    /usr/bin/time -f '{"wall_s": %e, "user_s": %U, "sys_s": %S, "rss_kib": %M}' -o "$out/scale-$mult.time" \
      "$gen" "$lake" "$plan" > "$out/scale-$mult.out"
    rm -rf "$lake"
  done
fi

python3 bench/table.py "$CARGO_TARGET_DIR/criterion" "$out" "$scale_base"
