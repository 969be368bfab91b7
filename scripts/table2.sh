#!/usr/bin/env bash
# The paper's Table 2 on the paper-180 plan: every collector, four seeds
# (four generation runs), averaged per collector. Release build; the lake
# goes to LAKE (default ./lake-table2) and is reused if complete.
#
#   bash scripts/table2.sh [LAKE] [SEEDS]       (SEEDS default "0 1 2 3")
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-${HOME:-/root}/.cache/magma-lake/target-release}"
lake="${1:-lake-table2}"
seeds="${2:-0 1 2 3}"
# MAGMA_BIN: an existing binary instead of a release build.
if [ -n "${MAGMA_BIN:-}" ]; then
  magma="$MAGMA_BIN"
else
  cargo build --release --quiet --bin magma
  magma="$CARGO_TARGET_DIR/release/magma"
fi
# The coach stands for the paper's 20B model: its calls count as 20B calls.
# collector, policy (the paper: the 4B rollout policy for MAGMA-GEN and its
# ablations, the 20B model for the capacity-privileged baselines).
collectors="magma-gen:small best-of-n:large cleaner:large autotraj:large expert:large no-coach:small no-reexec:small"
for seed in $seeds; do
  for cp in $collectors; do
    c="${cp%%:*}"; p="noisy-oracle:${cp##*:}"
    run="$c-s$seed"
    if [ -f "$lake/runs/$run/run.json" ]; then resume=--resume; else resume=; fi
    "$magma" gen --lake "$lake" --run "$run" --collector "$c" --policy "$p" \
      --plan data/plans/paper-180.toml --seed "$seed" --jobs "$(nproc)" $resume >&2
  done
done
"$magma" query --lake "$lake" "
WITH calls AS (
  SELECT run,
         SUM(CASE WHEN resource = 'model_calls' AND (model = 'noisy-oracle:large' OR role LIKE 'coach%') THEN value ELSE 0 END) AS calls_20b,
         SUM(CASE WHEN resource = 'model_calls' AND model = 'noisy-oracle:small' THEN value ELSE 0 END) AS calls_4b,
         SUM(CASE WHEN resource = 'model_calls' AND role LIKE 'coach%' THEN value ELSE 0 END) AS coach_calls,
         SUM(CASE WHEN resource = 'transitions' THEN value ELSE 0 END) AS transitions,
         SUM(CASE WHEN resource = 'positive_examples' THEN value ELSE 0 END) AS positives
  FROM budget GROUP BY run
),
props AS (
  SELECT run, SUM(proposed) AS proposed, SUM(validated) AS validated FROM proposals GROUP BY run
)
SELECT c.collector, COUNT(*) AS runs,
       ROUND(AVG(k.calls_20b)) AS \"20B calls\",
       ROUND(AVG(k.calls_4b)) AS \"4B calls\",
       ROUND(AVG(k.coach_calls)) AS \"coach calls\",
       ROUND(AVG(k.transitions)) AS transitions,
       ROUND(100 * AVG(c.coverage), 2) AS \"coverage %\",
       ROUND(100 * STDDEV(c.coverage), 2) AS \"sd %\",
       ROUND(100 * AVG(CAST(c.stages_completed AS DOUBLE) / c.stages_planned), 2) AS \"completed %\",
       ROUND(AVG(k.positives)) AS \"positive examples\",
       ROUND(100 * CAST(SUM(p.validated) AS DOUBLE) / NULLIF(SUM(p.proposed), 0), 1) AS \"validated %\"
FROM stage_coverage c JOIN calls k ON k.run = c.run LEFT JOIN props p ON p.run = c.run
GROUP BY c.collector ORDER BY \"positive examples\" DESC"
