#!/usr/bin/env bash
# The GPU check of issue 7: CUDA tests, then the `infer` and `train` benchmarks at the `paper` config on
# the GPU, then one summary table. Installs nothing; each step has a time limit (490 s in all), so it
# stays under 8 minutes on one H100.
#
#     bash launch/gpu_check.sh                 # results under report/gpu/<date>/
#     OUT=/tmp/gpu bash launch/gpu_check.sh    # elsewhere
#     GPU_CHECK_STRICT=1 bash launch/gpu_check.sh   # also exit 1 when a performance goal is missed
#
# Uses the project's .venv if present, else `python3` (which must have the project's packages).
# Exit status: 0 all ran (goals are reported), 1 a test or benchmark failed (or a goal, when strict),
# 2 no CUDA device.
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
OUT=${OUT:-report/gpu/$(date +%Y%m%d-%H%M%S)}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

if ! "$PY" - <<'EOF'
import sys
try:
    import torch
except ImportError as e:
    print(f"gpu_check: cannot import torch with this python ({e}); create the project's .venv or set PYTHON=")
    sys.exit(1)
if not torch.cuda.is_available():
    print(f"gpu_check: no CUDA device is visible to torch {torch.__version__} "
          f"(built with CUDA {torch.version.cuda}); run this on a machine with an NVIDIA GPU and a CUDA build "
          "of torch")
    sys.exit(1)
print(f"gpu_check: torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"{torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}")
EOF
then
  exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | tee "$OUT/nvidia-smi.txt"

status=0
step() {  # step NAME TIMEOUT_S COMMAND...
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s): $*"
  local t0=$SECONDS
  timeout "$limit" "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  echo "$name $rc $((SECONDS - t0))" >> "$OUT/steps.txt"
  if [ "$rc" -ne 0 ]; then echo "=== $name FAILED (exit $rc)"; status=1; fi
}

: > "$OUT/steps.txt"
NGPU=$("$PY" -c "import torch; print(torch.cuda.device_count())")
MAXW=$(( NGPU < 2 ? 1 : 2 ))  # multi-GPU layouts (DDP, branch-parallel over NCCL) with 2 GPUs at most
step tests 180 "$PY" -m pytest tests/test_gpu.py -q -rs -p no:cacheprovider
COMMON=(--preset paper --device cuda --warmup 3 --steps 10 --repeats 3)
step infer_bf16 100 "$PY" launch/bench.py infer "${COMMON[@]}" --batch 100 --max-world "$MAXW" \
  --set gpu.autocast=bf16 --out "$OUT/infer_bf16"
step infer_fp32 60 "$PY" launch/bench.py infer "${COMMON[@]}" --batch 100 --max-world 1 --skip-executors \
  --out "$OUT/infer_fp32"
step train_bf16 150 "$PY" launch/bench.py train "${COMMON[@]}" --max-world "$MAXW" --micro-batches 1,2 \
  --set gpu.autocast=bf16 --out "$OUT/train_bf16"

"$PY" - "$OUT" "${GPU_CHECK_STRICT:-0}" <<'EOF' || status=1
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

out, strict = Path(sys.argv[1]), sys.argv[2] == "1"
console = Console(width=140)
rows, missed = [], []


def load(name):
    p = out / name
    return json.loads(p.read_text()) if p.exists() else None


for line in (out / "steps.txt").read_text().splitlines():
    name, rc, secs = line.split()
    rows.append((f"step {name}", "passed" if rc == "0" else f"FAILED (exit {rc})", f"{secs} s", ""))
for tag in ("infer_bf16", "infer_fp32"):
    r = load(f"{tag}/infer.json")
    if r is None:
        continue
    for row in r["rows"]:
        goal = ""
        if row["model"] == "ParallelNet" and row["layout"] == "single":
            ok = row["ms_per_scene"] <= 1.0
            goal = "<= 1 ms: " + ("met" if ok else "MISSED")
            if tag == "infer_bf16" and not ok:
                missed.append("inference")
        rows.append((f"{tag}: {row['label']}", f"{row['ms_per_scene']:.3f} ms / scene",
                     f"{row['ms_min']:.3f}..{row['ms_max']:.3f}", goal))
    for e in (r.get("executors") or {}).get("rows", []):
        rows.append((f"{tag}: executor {e['executor']}", f"{e['ms_per_scene']:.3f} ms / scene",
                     f"{1000 / e['max']:.3f}..{1000 / e['min']:.3f}",
                     "fastest" if e["executor"] == r["executors"]["fastest"] else ""))
    if r.get("executors"):
        rows.append((f"{tag}: auto picks", r["executors"]["auto"], "", ""))
r = load("train_bf16/train.json")
if r is not None:
    for row in r["rows"]:
        goal = ""
        if row["layout"] == "single":
            ok = row["samples_per_s"] >= 1000
            goal = ">= 1000 samples/s: " + ("met" if ok else "MISSED")
            if not ok:
                missed.append("training")
        rows.append((f"train_bf16: {row['label']}", f"{row['samples_per_s']:.0f} samples/s",
                     f"{row['min']:.0f}..{row['max']:.0f}", goal))
    for e in (r.get("executors") or {}).get("rows", []):
        rows.append((f"train_bf16: executor {e['executor']}", f"{e['samples_per_s']:.0f} samples/s",
                     f"{e['min']:.0f}..{e['max']:.0f}",
                     "fastest" if e["executor"] == r["executors"]["fastest"] else ""))
    rows.append(("train: T_b / T_f", f"{1000 * r['stages']['T_b']:.1f} / {1000 * r['stages']['T_f']:.1f} ms", "",
                 ""))
table = Table(title=f"gpu_check summary ({out})")
for col in ("what", "result", "spread / time", "goal"):
    table.add_column(col)
for row in rows:
    table.add_row(*row)
console.print(table)
machine = (load("train_bf16/train.json") or load("infer_bf16/infer.json") or {}).get("machine", {})
console.print(f"machine: {machine.get('gpu', '?')} x{machine.get('gpus', '?')}, torch {machine.get('torch', '?')}, "
              f"{machine.get('date', '?')}")
if missed:
    console.print(f"[yellow]goals missed: {', '.join(missed)}[/]")
sys.exit(1 if (strict and missed) else 0)
EOF
echo "gpu_check: results in $OUT (exit $status)"
exit $status
