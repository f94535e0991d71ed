#!/usr/bin/env bash
# The bundle for an offline GPU node (an air-gapped cluster's node whose image has its own Python and torch
# and no package index): the wheels its image lacks, optionally the mini world, a size check, and the one
# command that runs launch/gpu_check.sh there. Runs from a fresh clone: it needs only python3 with pip and
# packaging and a package index here (docs/offline-gpu-node.md).
#
#     bash launch/gpu_bundle.sh                # download the wheels, check them and the size, print the command
#     bash launch/gpu_bundle.sh --with-world   # also pack the mini world (built with SUMO when worlds/mini is absent)
#     bash launch/gpu_bundle.sh --print        # only check the size and print the command
#
# Makes (git-ignored): .whl/ (the wheels launch/offline_image.sh names, CPython 3.12 manylinux x86_64, each
# wheel's Requires-Dist checked against the image) and, with --with-world, .offline/mini-world.tar.gz (the
# `mini` world, seed 0; MINI_WORLD_SRC=DIR packs another). The check does not need the world: without it
# the tests that train on one build it with SUMO or are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."
. launch/offline_image.sh

PRINT_ONLY=0 WITH_WORLD=0
case "${1:-}" in
  "") ;;
  --print) PRINT_ONLY=1 ;;
  --with-world) WITH_WORLD=1 ;;
  -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
  *) echo "gpu_bundle: unknown argument ${1} (--print, --with-world or nothing)" >&2; exit 2 ;;
esac
PY=${PIP_PYTHON:-python3}   # any python with pip and packaging: it only downloads, for CPython 3.12
WORLD_SRC=${MINI_WORLD_SRC:-worlds/mini}
node() { "$PY" -m launch.benchmarks.offline_node "$@"; }

if [ "$PRINT_ONLY" = 0 ]; then
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  echo "gpu_bundle: downloading ${OFFLINE_BUNDLE_WHEELS[*]}"
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version "$OFFLINE_PYTHON_VERSION" \
      --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
      --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$tmp/whl" "${OFFLINE_BUNDLE_WHEELS[@]}" \
    || { echo "gpu_bundle: pip download failed (is a package index reachable from here?)" >&2; exit 1; }
  mkdir -p "$OFFLINE_WHL_DIR"
  rm -f "$OFFLINE_WHL_DIR"/*.whl   # one version of each: two would stop the install there
  mv "$tmp"/whl/*.whl "$OFFLINE_WHL_DIR"/
  export OFFLINE_IMAGE_PACKAGES OFFLINE_NOT_CARRIED
  OFFLINE_NOT_CARRIED=$(for k in "${!OFFLINE_NOT_CARRIED_WHY[@]}"; do printf '%s\t%s\n' "$k" "${OFFLINE_NOT_CARRIED_WHY[$k]}"; done)
  node wheels "$OFFLINE_WHL_DIR" "$OFFLINE_PYTHON_VERSION"
  if [ "$WITH_WORLD" = 1 ]; then
    if [ ! -f "$WORLD_SRC/world.json" ]; then
      [ "$WORLD_SRC" = worlds/mini ] || { echo "gpu_bundle: MINI_WORLD_SRC=$WORLD_SRC holds no world" >&2; exit 1; }
      [ -x .venv/bin/parallelnet ] || { echo "gpu_bundle: no worlds/mini and no .venv to build it with SUMO; run \`make setup\` first" >&2; exit 1; }
      .venv/bin/parallelnet world --out worlds/mini --preset mini --seed 0
    fi
    node world "$WORLD_SRC"
    mkdir -p "$OFFLINE_CARRY_DIR"
    # byte-stable archive: sorted names, no times or owners; unpacks to mini/
    tar --sort=name --mtime=@0 --owner=0 --group=0 --numeric-owner --transform "s|^$(basename "$WORLD_SRC")|mini|" \
      -C "$(dirname "$WORLD_SRC")" -cf - "$(basename "$WORLD_SRC")" | gzip -9n > "$tmp/world.tar.gz"
    mv "$tmp/world.tar.gz" "$OFFLINE_WORLD_ARCHIVE"
  fi
fi

[ -d "$OFFLINE_WHL_DIR" ] || { echo "gpu_bundle: no $OFFLINE_WHL_DIR; run bash launch/gpu_bundle.sh (without --print)" >&2; exit 1; }
CARRY=("$OFFLINE_WHL_DIR"); [ -f "$OFFLINE_WORLD_ARCHIVE" ] && CARRY+=("$OFFLINE_CARRY_DIR")
for p in "${CARRY[@]}"; do
  git check-ignore -q "$p" || { echo "gpu_bundle: $p is not git-ignored (see .gitignore)" >&2; exit 1; }
done
node size "$OFFLINE_LIMIT_BYTES" "${CARRY[@]}"

# --- the one command on the node: install the wheels beside the image's packages, run the check ------------
CMD='python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site:$PWD || exit; python3 -c "import site; open(site.getsitepackages()[0] + \"/parallelnet-offline.pth\", \"w\").write(\"/tmp/site\n\")" || echo "no .pth: subprocesses that reset PYTHONPATH miss /tmp/site"; if [ -f .offline/mini-world.tar.gz ]; then mkdir -p /tmp/offline && tar -xzf .offline/mini-world.tar.gz -C /tmp/offline && export MINI_WORLD=/tmp/offline/mini; fi; export PYTHON=python3 PYTHONUNBUFFERED=1; R=${OUT:-report}; mkdir -p "$R"; OUT=/tmp/gpu_check bash launch/gpu_check.sh 2>&1 | tee "$R/gpu_check.log"; rc=${PIPESTATUS[0]}; tar -czf "$R/gpu_check.tgz" -C /tmp gpu_check; exit $rc'
echo
echo "gpu_bundle: copy the working tree with ${CARRY[*]} to the node and run there, from the checkout (${#CMD} characters):"
echo
echo "$CMD"
echo
echo "It installs the wheels into /tmp/site (also named by a .pth, for subprocesses that set PYTHONPATH"
echo "themselves), unpacks the world when it was packed, runs launch/gpu_check.sh with OUT=/tmp/gpu_check and"
echo "leaves gpu_check.log and gpu_check.tgz (the results folder) under \$OUT (default report/)."
