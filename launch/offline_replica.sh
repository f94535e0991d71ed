#!/usr/bin/env bash
# Prove on a workstation, without a GPU, that the project runs on the offline GPU node's own image with
# only the bundle of launch/gpu_bundle.sh on top: a venv like the image (.venv-offline: Python 3.12, torch
# 2.11, torchvision 0.26, numpy 2.x and the image's other packages the project touches, nothing from the
# project's own requirements beyond that), the bundle's wheels installed as they are there (pip --no-index
# --no-deps --target DIR, then PYTHONPATH=DIR:$PWD; the project itself is not installed), the mini world
# (packed by `gpu_bundle.sh --with-world`, else built here) named by MINI_WORLD, and no SUMO. Then:
#   1. the venv holds nothing the image lacks (launch/offline_image.sh's list)
#   2. imports: every module of launch, parallel_backbones, fusion, data, every devkit module they import
#   3. `parallelnet world --check` of the world (the devkit end to end on numpy 2)
#   4. the CPU tests: pytest -m "not slow" (OFFLINE_TESTS="tests/test_x.py ..." runs those instead)
#   5. bash launch/gpu_check.sh --dry-run (PYTHON and MINI_WORLD set as on the node)
# and a table of the steps. Exit 1 when any step failed. The checks are launch/benchmarks/offline_node.py.
#
#     bash launch/offline_replica.sh                          # set-up (first time: torch 2.11, ~5 GB), checks
#     OFFLINE_SKIP_BUNDLE=1 bash launch/offline_replica.sh    # use .whl/ and .offline/ as they are
#
# Runs at nice 10; OFFLINE_TEST_TIMEOUT (default 3000 s) bounds the test step. Logs: .venv-offline/logs/.
set -uo pipefail
cd "$(dirname "$0")/.."
. launch/offline_image.sh
REPO=$PWD
VENV=${OFFLINE_VENV:-.venv-offline}         # OFFLINE_VENV=/abs/path reuses a replica made elsewhere
case $VENV in /*) ;; *) VENV=$REPO/$VENV ;; esac
SITE=$VENV/bundle-site                      # the node's /tmp/site
WORK=$(mktemp -d "${TMPDIR:-/tmp}/offline-replica.XXXXXX")   # the unpacked world, pytest's temporary folders
trap 'rm -rf "$WORK"' EXIT
LOGS=$VENV/logs                              # bundle.log, check.log, pytest.log, gpu_check.log of the last run
mkdir -p "$LOGS"
NICE=(nice -n 10)

quiet() {  # a command, minus pip's notes about configured local indexes that do not exist
  "$@" 2>&1 | grep -v 'is ignored: it is neither a file nor a directory'
  return "${PIPESTATUS[0]}"
}
die() { echo "offline_replica: $*" >&2; exit 1; }

# --- set-up ---------------------------------------------------------------------------------------------
if [ "${OFFLINE_SKIP_BUNDLE:-0}" != 1 ]; then
  bash launch/gpu_bundle.sh --with-world >"$LOGS/bundle.log" 2>&1 || { cat "$LOGS/bundle.log"; die "gpu_bundle.sh failed"; }
  grep -E '^offline_node: ' "$LOGS/bundle.log"
fi
[ -d "$OFFLINE_WHL_DIR" ] && [ -f "$OFFLINE_WORLD_ARCHIVE" ] || die "no bundle: run bash launch/gpu_bundle.sh --with-world"

if [ ! -x "$VENV/bin/python" ]; then
  echo "offline_replica: creating $VENV (Python $OFFLINE_PYENV_VERSION)"
  if command -v pyenv >/dev/null && pyenv versions --bare | grep -qx "$OFFLINE_PYENV_VERSION"; then
    PYENV_VERSION=$OFFLINE_PYENV_VERSION pyenv exec python -m venv "$VENV" || die "venv failed"
  elif command -v "python$OFFLINE_PYTHON_VERSION" >/dev/null; then
    "python$OFFLINE_PYTHON_VERSION" -m venv "$VENV" || die "venv failed"
  else
    die "no Python $OFFLINE_PYTHON_VERSION (pyenv install $OFFLINE_PYENV_VERSION)"
  fi
fi
PY=$VENV/bin/python
"$PY" -c "import sys; assert sys.version_info[:2] == tuple(map(int, '$OFFLINE_PYTHON_VERSION'.split('.')))" \
  || die "$VENV is not Python $OFFLINE_PYTHON_VERSION: remove it"
STAMP=$VENV/.image-packages
if [ "$(cat "$STAMP" 2>/dev/null)" != "${OFFLINE_IMAGE_PINS[*]}" ]; then
  echo "offline_replica: installing the image's packages: ${OFFLINE_IMAGE_PINS[*]} (torch's CUDA build is large)"
  quiet "${NICE[@]}" "$PY" -m pip install -q --upgrade pip || die "pip upgrade failed"
  quiet "${NICE[@]}" "$PY" -m pip install -q "${OFFLINE_IMAGE_PINS[@]}" || die "installing the image's packages failed"
  echo "${OFFLINE_IMAGE_PINS[*]}" > "$STAMP"
fi
rm -rf "$SITE"
quiet "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" \
  "$OFFLINE_WHL_DIR"/*.whl || die "installing the bundle's wheels failed"
# Some tests start subprocesses with PYTHONPATH=<repo> alone (tests/test_cli_errors.py, test_torchrun.py,
# test_train.py, test_runner.py): a .pth in the interpreter's site-packages keeps the wheels visible to
# them, as the node's command does there.
"$PY" -c "import site, sys; open(site.getsitepackages()[0] + '/parallelnet-offline.pth', 'w').write(sys.argv[1] + '\n')" \
  "$SITE" || die "writing the .pth failed"
mkdir -p "$WORK/world" && tar -xzf "$OFFLINE_WORLD_ARCHIVE" -C "$WORK/world" || die "unpacking the world failed"

# what the node's command sets (launch/gpu_bundle.sh prints it), plus a clean environment
export PYTHONPATH=$SITE:$REPO PYTHONNOUSERSITE=1 PYTHONUNBUFFERED=1
export MINI_WORLD=$WORK/world/mini PARALLELNET_MINI_WORLD=$WORK/world/mini PYTHON=$PY
export PATH=$VENV/bin:$(echo "$PATH" | tr ':' '\n' | grep -v -e "$REPO/.venv/bin" -e '/sumo' | paste -sd:)
unset SUMO_HOME VIRTUAL_ENV

steps=()
record() { steps+=("$1|$2|$3"); }  # name, exit status, what

# --- 1. nothing beyond the image ----------------------------------------------------------------------
OFFLINE_IMAGE_PACKAGES=$OFFLINE_IMAGE_PACKAGES OFFLINE_VENV_EXTRA_OK="${!OFFLINE_VENV_EXTRA_OK[*]}" \
  "$PY" -m launch.benchmarks.offline_node venv "$SITE"
record "venv = image" $? "no distribution outside the image's list"

# --- 2. imports -----------------------------------------------------------------------------------------
"$PY" -m launch.benchmarks.offline_node imports
record imports $? "launch, parallel_backbones, fusion, data, all their modules, the devkit's used modules"

# --- 3. the devkit end to end ---------------------------------------------------------------------------
timeout 900 "${NICE[@]}" "$PY" -m launch.cli world --check "$MINI_WORLD" >"$LOGS/check.log" 2>&1
rc=$?
tail -n 25 "$LOGS/check.log"
record "world --check" $rc "parallelnet world --check of the carried mini world (devkit, baselines, metrics)"

# --- 4. the CPU tests -----------------------------------------------------------------------------------
read -r -a tests <<< "${OFFLINE_TESTS:-}"
[ ${#tests[@]} -gt 0 ] || tests=(-m "not slow")
mkdir -p "$WORK/pytest"
timeout "${OFFLINE_TEST_TIMEOUT:-3000}" "${NICE[@]}" "$PY" -m pytest -q -p no:cacheprovider \
  --durations=15 --basetemp "$WORK/pytest" "${tests[@]}" 2>&1 | tee "$LOGS/pytest.log" | grep -v -E '^(\.|s|F|E|x)+ *\[ *[0-9]+%\]$'
rc=${PIPESTATUS[0]}
record pytest $rc "pytest ${tests[*]}: $(grep -E '(passed|failed|error|skipped|deselected).* in [0-9.]+s' \
  "$LOGS/pytest.log" | tail -1 | tr -d '=' | sed 's/^ *//; s/ *$//')"

# --- 5. the GPU check's dry run ---------------------------------------------------------------------------
timeout 900 bash launch/gpu_check.sh --dry-run 2>&1 | tee "$LOGS/gpu_check.log" | tail -n 40
rc=${PIPESTATUS[0]}
record "gpu_check --dry-run" $rc "bash launch/gpu_check.sh --dry-run (PYTHON=$PY, MINI_WORLD set)"

# --- summary ----------------------------------------------------------------------------------------------
echo
status=0
printf '%-22s %-8s %s\n' step result what
for s in "${steps[@]}"; do
  IFS='|' read -r name rc what <<< "$s"
  if [ "$rc" = 0 ]; then res=passed; else res="FAILED($rc)"; status=1; fi
  printf '%-22s %-8s %s\n' "$name" "$res" "$what"
done
exit $status
