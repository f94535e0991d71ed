#!/usr/bin/env bash
# The one-GPU check (docs/gpu.md): CUDA tests of the executors, the trainer and the branch-parallel runner
# (2 and 4 ranks sharing the GPU, a 1-rank NCCL step, resume across device counts), then the `infer` and
# `train` benchmarks at the `paper` config, then one summary table against the goals, also written as JSON.
# Runs on an offline GPU node too (docs/offline-gpu-node.md: the bundle of launch/gpu_bundle.sh).
#
#     bash launch/gpu_check.sh --dry-run      # the steps, their limits and what each figure means; needs no GPU
#     bash launch/gpu_check.sh                # results under $OUT (default report/gpu/<date>)
#
# Environment: PYTHON (default .venv/bin/python, else python3), OUT, MINI_WORLD (optional: a built mini world
# for the tests that train on one; without it they build one with SUMO or are skipped), GPU_CHECK_STRICT=1
# (exit 1 when a goal is missed), GPU_CHECK_COMPILE=1 (also torch.compile's test: the tests step gets 300 s
# and the check no longer fits 7 minutes). Every step runs under its own `timeout` and every test under a
# cap below it (pytest-timeout), test names are printed as they start, and each step's status is written
# before the next one starts, so a step that fails or overruns never loses what the others measured.
# Exit status: 0 every step ran (goals are reported), 1 a step failed (or a goal, when strict), 2 no GPU.
set -u
cd "$(dirname "$0")/.."
if [ "${GPU_CHECK_COMPILE:-0}" = 1 ]; then GPU_CHECK_TESTS_S=300; fi

# name, limit in seconds, what it runs (the limits add up to at most 7 minutes: a rerun fits a 15-minute slot)
STEPS=(
  "env|15|torch, CUDA and the GPU, TF32 flags: env.json"
  "tests|${GPU_CHECK_TESTS_S:-150}|pytest tests/test_gpu.py: executors (fp32, bf16), the trainer, the runner on one GPU (2 and 4 ranks sharing it, 1-rank NCCL step with clipping and the checkpoint gather), resume across device counts"
  "infer|90|bench infer --preset paper --batch 100: bf16 (sequential and streams executors), then fp32 (all three, batched included)"
  "train|150|bench train --preset paper: bf16, single process (and DDP / branch-parallel when >= 2 GPUs), executors"
  "summary|15|one table against the goals: summary.json"
)
# what the figures mean (printed by --dry-run; gpu_summary.py writes the same notes into summary.json)
FIGURES=(
  "ms / scene (infer): one batch of 100 synthetic scenes through the model, CUDA events; compute only (no data loading, no rasterization)"
  "samples/s (train): forward + backward + optimizer step on one synthetic batch, CUDA events; compute only"
  "bf16 rows: autocast bf16, loss in fp32; fp32 rows: matmuls in strict fp32, convolutions in TF32 (cudnn.allow_tf32, torch's default; env.json records both flags)"
  "T_b / T_f: one branch's and the fusion + loss's forward + backward, the inputs of bench plan"
  "one GPU cannot show: NCCL point-to-point between ranks (2 GPUs), DDP and branch-parallel speed-ups across GPUs; the runner's ranks here share one GPU"
)
total=0
for s in "${STEPS[@]}"; do total=$((total + $(cut -d'|' -f2 <<<"$s"))); done
TEST_CAP=$(( ${GPU_CHECK_TESTS_S:-150} - 30 ))  # one test's cap: the step's limit minus start-up and the summary line

if [ "${1:-}" = "--dry-run" ]; then
  printf '%-8s %6s  %s\n' step limit what
  for s in "${STEPS[@]}"; do IFS='|' read -r name limit what <<<"$s"; printf '%-8s %5ss  %s\n' "$name" "$limit" "$what"; done
  printf 'total    %5ss  (at most 420 s; the machine start is not counted; each test capped at %ss)\n' "$total" "$TEST_CAP"
  echo "figures:"
  for f in "${FIGURES[@]}"; do echo "  - $f"; done
  exit 0
elif [ -n "${1:-}" ]; then
  echo "gpu_check: unknown argument $1; use --dry-run or nothing" >&2
  exit 2
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
  echo "gpu_check: no CUDA device is visible to $PY (or it has no torch); run this on a machine with an NVIDIA GPU (bash launch/gpu_check.sh --dry-run lists the steps)" >&2
  exit 2
fi
OUT=${OUT:-report/gpu/$(date +%Y%m%d-%H%M%S)}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
if [ -n "${MINI_WORLD:-}" ]; then export PARALLELNET_MINI_WORLD="$MINI_WORLD"
elif [ -d worlds/mini ]; then export PARALLELNET_MINI_WORLD="$PWD/worlds/mini"; fi

status=0
: > "$OUT/steps.jsonl"
limit_of() { for s in "${STEPS[@]}"; do IFS='|' read -r n l _ <<<"$s"; [ "$n" = "$1" ] && echo "$l"; done; }
step() {  # step NAME COMMAND... : run under the step's limit, log, record its status at once
  local name=$1; shift
  local limit; limit=$(limit_of "$name")
  echo "=== $name (limit ${limit}s): $*"
  local t0=$SECONDS
  timeout --kill-after=5 "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  tail -n "$([ "$name" = summary ] && echo 60 || echo 25)" "$OUT/$name.log"
  printf '{"step": "%s", "rc": %d, "seconds": %d, "limit": %d}\n' "$name" "$rc" "$((SECONDS - t0))" "$limit" >> "$OUT/steps.jsonl"
  if [ "$rc" -ne 0 ]; then echo "=== $name FAILED (exit $rc$([ "$rc" -eq 124 ] && echo ', time limit'))"; status=1; fi
}

step env "$PY" -m launch.benchmarks.offline_node env "$OUT/env.json"
NGPU=$("$PY" -c "import torch; print(torch.cuda.device_count())")
MAXW=$(( NGPU < 2 ? 1 : 2 ))  # layouts of several GPUs (DDP, branch-parallel over NCCL) with 2 GPUs at most
# torch.compile's test (one to three minutes of compilation) does not fit the budget: GPU_CHECK_COMPILE=1 adds it
KEEP=(-k "not compile"); [ "${GPU_CHECK_COMPILE:-0}" = 1 ] && KEEP=()
step tests "$PY" -m pytest tests/test_gpu.py -v -rs -p no:cacheprovider --timeout="$TEST_CAP" "${KEEP[@]}" --junitxml="$OUT/tests.xml"
COMMON=(--preset paper --device cuda --warmup 3 --steps 10 --repeats 3)
step infer bash -c "'$PY' launch/bench.py infer ${COMMON[*]} --batch 100 --max-world $MAXW --set gpu.autocast=bf16 --out '$OUT/infer_bf16' && '$PY' launch/bench.py infer ${COMMON[*]} --batch 100 --max-world 1 --out '$OUT/infer_fp32'"
step train "$PY" launch/bench.py train "${COMMON[@]}" --max-world "$MAXW" --micro-batches 1 --set gpu.autocast=bf16 --out "$OUT/train_bf16" --trace "$OUT/train_bf16/trace"
# the throughput plan from this GPU's costs (validated on the rows it measured), then the summary
step summary bash -c "'$PY' launch/bench.py plan --from '$OUT/train_bf16/train.json' --gpus 64 --out '$OUT/plan' > '$OUT/plan.log' 2>&1; '$PY' -m launch.benchmarks.gpu_summary '$OUT' '${GPU_CHECK_STRICT:-0}'"
echo "gpu_check: results in $OUT (exit $status)"
exit $status
