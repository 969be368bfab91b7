#!/usr/bin/env bash
# Benchmarks with peers side by side, in one run, printed as one table of
# ratios. Builds in release (CARGO_TARGET_DIR defaults to a cache outside
# the clone), generates the benchmark lakes once into the cache, and runs
# each comparison on the same files. See BENCHMARKS.md.
#
#   bash bench/run.sh [TASKS_PER_BLOCK]     (default 2500: ~1M transitions)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${HOME:-/root}/.cache/magma-lake/target-release}"
cache="${HOME:-/root}/.cache/magma-lake/bench"
mkdir -p "$cache"
per_block="${1:-2500}"

cargo build --release --quiet --bin magma
magma="$CARGO_TARGET_DIR/release/magma"

# Python with DuckDB, pinned as the tests pin it.
reqs=tests/python/requirements.txt
tag=$(sha256sum "$reqs" | cut -c1-12)
venv="$cache/pyenv-$tag"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$reqs"
fi

# The lake: magma-gen over the symbolic plan, TASKS_PER_BLOCK tasks per block.
lake="$cache/lake-symbolic-$per_block"
if [ ! -f "$lake/.complete" ]; then
  rm -rf "$lake"
  plan="$cache/plan-$per_block.toml"
  sed "s/^tasks = .*/tasks = $per_block/" bench/plans/symbolic.toml > "$plan"
  echo "generating $lake ..." >&2
  /usr/bin/time -f "generated in %e s, peak RSS %M KiB" \
    "$magma" gen --lake "$lake" --run mg --collector magma-gen --plan "$plan" --jobs "$(nproc)" >&2
  touch "$lake/.complete"
fi

metrics=$("$venv/bin/python" bench/metrics_vs_duckdb.py "$magma" "$lake" 3)

python3 - "$metrics" <<'PY'
import json, sys
m = json.loads(sys.argv[1])
rows = [
    ("magma metrics vs DuckDB, same SQL, same files",
     f"{m['transitions']:,} transitions", f"{m['magma_s']:.3f} s", f"{m['duckdb_s']:.3f} s", m["ratio"], "<= 1.0"),
]
print(f"{'comparison':<48} {'size':>22} {'ours':>10} {'peer':>10} {'ratio':>7}  target")
for name, size, ours, peer, ratio, target in rows:
    print(f"{name:<48} {size:>22} {ours:>10} {peer:>10} {ratio:>7.2f}  {target}")
PY
