#!/usr/bin/env bash
# issue 26, the "which model" table: plans optimised in P1, P2 (early-stopped and long), P2 with P0
# selection, P3 and P0 directly for one engagement, all Bernstein order 7, all stopped by iteration
# budgets and seeds (no wall-clock limit). Run from the repository root with PYTHONPATH=$PWD:
#   OUT=runs/issue26_50v50 benchmarks/issue26/which_model.sh --scenario paper_50v50 --layout-seed 0
#   OUT=runs/issue26_task  benchmarks/issue26/which_model.sh --task paper_calibrated:paper_50v50 --draw 0
# then fly the plans with benchmarks/issue26/fly.sh. Each command's wall time and load average go to
# $OUT/log.txt; a plan already made is kept (delete its folder to make it again).
set -euo pipefail
PY=${PY:-python}
OUT=${OUT:?set OUT to the folder of the plans}
WHERE=("$@")
mkdir -p "$OUT"
COMMON=("${WHERE[@]}" --order 7 --threads 1 --no-progress)
SEL=(--p0-select-every 5 --p0-select-runs 400 --p0-screen-runs 100 --p0-finalists 3)
run() {  # name, then the optimize arguments
  local name=$1; shift
  if [ -f "$OUT/$name/trajectory.npz" ]; then echo "$name: done"; return; fi
  local l0; l0=$(cut -d' ' -f1 /proc/loadavg); local t0; t0=$(date +%s)
  $PY -m train.cli optimize "${COMMON[@]}" --out "$OUT/$name" "$@"
  echo "$name wall $(( $(date +%s) - t0 )) s load $l0 -> $(cut -d' ' -f1 /proc/loadavg) :: $*" >> "$OUT/log.txt"
}
run p2_early --mode P2 --iters 20 --p0-select-every 0
run p1       --mode P1 --iters 20 --p0-select-every 0
run p3       --mode P3 --iters 20 --p0-select-every 0
run p2_long  --mode P2 --iters 100 "${SEL[@]}"   # trajectory.npz: P0-selected; trajectory_model_best.npz: the long plan
run p0       --mode P0 --starts init --init "$OUT/p2_early/trajectory.npz" --iters 20 --lr 0.05 --lr-final 0.01 \
             --p0-runs 32 --p0-resample-every 5 --p0-select-every 4 --p0-select-runs 400 --p0-screen-runs 100 --p0-finalists 3
if [ "${EXTRA_P0:-0}" = 1 ]; then  # the task draw only (run there after the rows above): P0 from the P0-selected P2 plan
  run p0_from_sel    --mode P0 --starts init --init "$OUT/p2_long/trajectory.npz" --iters 20 --lr 0.05 --lr-final 0.01 \
                     --p0-runs 32 --p0-resample-every 5 --p0-select-every 4 --p0-select-runs 400 --p0-screen-runs 100 --p0-finalists 3
  run p0_from_sel_64 --mode P0 --starts init --init "$OUT/p2_long/trajectory.npz" --iters 12 --lr 0.02 --lr-final 0.005 \
                     --p0-runs 64 --p0-resample-every 4 --p0-select-every 3 --p0-select-runs 400 --p0-screen-runs 100 --p0-finalists 3
fi
