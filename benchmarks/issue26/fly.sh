#!/usr/bin/env bash
# issue 26, the "which model" table: fly the plans of benchmarks/issue26/which_model.sh in P0 on fresh
# evaluation draws (seed 8026: no optimisation or selection uses it; theirs are negative seeds), every
# plan on the same draws (paired), and write $OUT/eval/p0_plans.md / .json. Same arguments as
# which_model.sh, e.g.
#   OUT=runs/issue26_task benchmarks/issue26/fly.sh --task paper_calibrated:paper_50v50 --draw 0
set -euo pipefail
PY=${PY:-python}
OUT=${OUT:?set OUT to the folder of the plans}
RUNS=${RUNS:-1000}
P="P0 direct (20 it x 32 from P2 early)=$OUT/p0/trajectory.npz"
P+=",P2 early-stopped (20 it)=$OUT/p2_early/trajectory.npz"
P+=",P2 + P0 selection (of 100 it)=$OUT/p2_long/trajectory.npz"
P+=",P2 long (100 it)=$OUT/p2_long/trajectory_model_best.npz"
P+=",P1 (20 it)=$OUT/p1/trajectory.npz"
P+=",P3 (20 it)=$OUT/p3/trajectory.npz"
if [ "${EXTRA_P0:-0}" = 1 ]; then  # which_model.sh's EXTRA_P0 rows
  P+=",P0 from P2 + sel. (20 it x 32)=$OUT/p0_from_sel/trajectory.npz"
  P+=",P0 from P2 + sel. (12 it x 64)=$OUT/p0_from_sel_64/trajectory.npz"
  # the iterates the P0 objective itself ranks best on its own samples (no P0 validation)
  P+=",P0 12 it x 64 unselected (best on its sample: it 12)=$OUT/p0_from_sel_64/trajectory_model_best.npz"
  P+=",P0 20 it x 32 from P2 early unselected (it 1)=$OUT/p0/trajectory_model_best.npz"
fi
l0=$(cut -d' ' -f1 /proc/loadavg); t0=$(date +%s)
$PY -m train.cli reproduce --plans "$P" "$@" --runs "$RUNS" --seed 8026 --threads 1 --out "$OUT/eval"
echo "eval wall $(( $(date +%s) - t0 )) s load $l0 -> $(cut -d' ' -f1 /proc/loadavg) :: $* --runs $RUNS" >> "$OUT/log.txt"
