#!/usr/bin/env bash
# ParallelNet and MTP at the paper config on one GPU within BUDGET_S seconds (docs/gpu.md): the small
# world's 300 px cache, rate probes, as many of the 20 epochs (and steps) as fit, both scored on val.
#
#     bash launch/gpu_paper.sh --dry-run       # the plan and its time estimate; needs no GPU
#     bash launch/gpu_paper.sh                 # results under $OUT (default report/gpu-paper)
#
# Environment: PYTHON (default .venv/bin/python, else python3), OUT (small JSON results), SCRATCH (cache
# and checkpoints, default /tmp/parallelnet-gpu-paper), SMALL_WORLD (the small world's dataroot, default
# worlds/small; copied to an offline node, which has no SUMO), BUDGET_S (default 480).
# Exit status: 0 both models trained and evaluated, 1 a stage failed, 2 no GPU or no world.
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
exec "$PY" -m launch.experiments.gpu_paper --world "${SMALL_WORLD:-worlds/small}" \
  --out "${OUT:-report/gpu-paper}" --scratch "${SCRATCH:-/tmp/parallelnet-gpu-paper}" \
  --budget-s "${BUDGET_S:-480}" "$@"
