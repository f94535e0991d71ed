"""The checks behind the offline-GPU-node scripts (launch/gpu_bundle.sh, launch/offline_replica.sh,
launch/gpu_check.sh): an air-gapped cluster's GPU node whose image has its own Python and torch and no
package index gets the wheels it lacks, and this module says whether they are enough
(docs/offline-gpu-node.md).

    python -m launch.benchmarks.offline_node wheels .whl 3.12          # every Requires-Dist is met
    python -m launch.benchmarks.offline_node world worlds/mini         # a --preset mini --seed 0 world
    python -m launch.benchmarks.offline_node size LIMIT PATH...        # the working tree + PATHs fit LIMIT
    python -m launch.benchmarks.offline_node env OUT/env.json          # torch, CUDA and the GPU (the check)
    python -m launch.benchmarks.offline_node venv SITE                 # a replica holds only the image's
    python -m launch.benchmarks.offline_node imports                   # every module imports

Stdlib and ``packaging`` only at import (the node's Python may have nothing else yet). The image's package
list and the requirements known safe to leave out come from the environment (``OFFLINE_IMAGE_PACKAGES``,
``OFFLINE_NOT_CARRIED``: ``name<TAB>why`` lines, ``OFFLINE_VENV_EXTRA_OK``), set by
launch/offline_image.sh. Each command prints what it checked and exits 1 with the reason when it fails.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

MARKER_ENV = {"sys_platform": "linux", "platform_system": "Linux", "platform_machine": "x86_64",
              "os_name": "posix", "implementation_name": "cpython",
              "platform_python_implementation": "CPython", "extra": ""}


def norm(name: str) -> str:
    """A distribution name as pip compares them: lower case, runs of ``-_.`` as one ``-``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirements(whl: Path) -> list[str]:
    """The ``Requires-Dist`` lines of a wheel's METADATA."""
    with zipfile.ZipFile(whl) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        lines = z.read(meta).decode().splitlines()
    return [x.split(":", 1)[1].strip() for x in lines if x.startswith("Requires-Dist:")]


def unmet_requirements(whl_dir: Path, python: str, image: set[str], not_carried: dict[str, str]) -> list[str]:
    """Requirements of the wheels in ``whl_dir`` (for CPython ``python``, linux x86_64) that neither the
    image, another carried wheel (at a satisfying version) nor ``not_carried`` answers; prints each."""
    from packaging.requirements import Requirement
    from packaging.version import Version

    env = {**MARKER_ENV, "python_version": python, "python_full_version": python + ".3"}
    carried = {norm(w.name.split("-")[0]): (Version(w.name.split("-")[1]), w)
               for w in sorted(whl_dir.glob("*.whl"))}
    bad = []
    for _, (_, whl) in sorted(carried.items()):
        print(f"  {whl.name} ({whl.stat().st_size / 1e6:.2f} MB)")
        for text in requirements(whl):
            r = Requirement(text)
            if r.marker is not None and not r.marker.evaluate(env):
                continue  # an extra, or another platform
            n, spec = norm(r.name), str(r.specifier) or "any"
            if n in carried:
                ok = r.specifier.contains(carried[n][0], prereleases=True)
                note = "" if ok else "  <- DOES NOT SATISFY"
                print(f"      {r.name} {spec}: carried {carried[n][0]}{note}")
                if not ok:
                    bad.append(f"{whl.name}: {r} but {carried[n][1].name} is carried")
            elif n in image:
                print(f"      {r.name} {spec}: in the image")
            elif n in not_carried:
                print(f"      {r.name} {spec}: not carried, {not_carried[n]}")
            else:
                print(f"      {r.name} {spec}: MISSING (neither in the image nor carried)")
                bad.append(f"{whl.name}: {r} is neither in the image nor carried")
    return bad


def world_problem(dataroot: Path) -> str | None:
    """Why ``dataroot`` is not the tests' mini world (``--preset mini --seed 0``), or ``None``."""
    try:
        args = json.loads((dataroot / "world.json").read_text())["arguments"]
    except (OSError, ValueError, KeyError) as e:
        return f"{dataroot} holds no world built by `parallelnet world` ({e})"
    if (args.get("preset"), args.get("seed")) != ("mini", 0):
        return (f"{dataroot} is preset {args.get('preset')!r} seed {args.get('seed')!r}; the tests need "
                "--preset mini --seed 0")
    return None


def tree_bytes(paths: list[str]) -> int:
    """Bytes of ``paths`` (files, links as links, folders walked)."""
    total = 0
    for p in paths:
        if os.path.islink(p) or os.path.isfile(p):
            total += os.lstat(p).st_size
        elif os.path.isdir(p):
            for d, _, names in os.walk(p):
                total += sum(os.lstat(os.path.join(d, n)).st_size for n in names)
    return total


def travel_size(carried: list[str]) -> tuple[int, dict[str, int]]:
    """``(total, parts)``: the git working tree (tracked + untracked, not ignored) plus ``carried``."""
    def ls(*a: str) -> list[str]:
        out = subprocess.run(["git", "ls-files", "-z", *a], capture_output=True, check=True).stdout
        return [f for f in out.decode().split("\0") if f]

    parts = {"tree": tree_bytes(ls() + ls("--others", "--exclude-standard"))}
    parts.update({p: tree_bytes([p]) for p in carried})
    return sum(parts.values()), parts


def gpu_env(path: Path) -> dict[str, object]:
    """torch, CUDA and the GPU as ``env.json`` (the check's first step)."""
    import time

    import torch

    query = ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"]
    smi = subprocess.run(query, capture_output=True, text=True).stdout.strip()
    info = {"date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "cuda": torch.version.cuda,
            "gpus": torch.cuda.device_count(), "gpu": torch.cuda.get_device_name(0), "nvidia_smi": smi,
            "python": sys.version.split()[0], "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
            "tf32_cudnn": torch.backends.cudnn.allow_tf32}
    path.write_text(json.dumps(info, indent=2))
    return info


def venv_extras(site: str, image: set[str], allowed: set[str]) -> list[str]:
    """Distributions of this interpreter's own environment (not ``site``, the carried wheels' folder)
    that the image's list lacks (``allowed`` excepted, with a note each)."""
    from importlib import metadata

    real_site = os.path.realpath(site)
    paths = [p for p in sys.path if (p.startswith(sys.prefix) or p.startswith(sys.base_prefix))
             and os.path.realpath(p) != real_site]
    have = {norm(d.metadata["Name"]): d.version for d in metadata.distributions(path=paths)}
    for n in sorted(allowed & set(have)):
        print(f"offline_node: the replica has {n} {have[n]}, not on the image's list: allowed")
    print(f"offline_node: Python {sys.version.split()[0]}; " + ", ".join(
        f"{n} {have[n]}" for n in ("torch", "torchvision", "numpy", "matplotlib", "scipy") if n in have))
    return [f"{n} {have[n]}" for n in sorted(have) if n not in image and n not in allowed]


def import_failures(root: Path = Path(".")) -> tuple[int, list[str]]:
    """Import every module of the project's packages and every devkit module they import; SUMO must not
    import (the node has none). -> ``(modules imported, failures)``."""
    import importlib
    import pkgutil

    bad, done = [], 0
    names = []
    for pkg in ("launch", "parallel_backbones", "fusion", "data"):
        mod = importlib.import_module(pkg)
        names += [info.name for info in pkgutil.walk_packages(mod.__path__, pkg + ".")]
    devkit: set[str] = set()
    for f in root.glob("*/**/*.py"):
        if f.parts[0] in {"launch", "parallel_backbones", "fusion", "data", "tests"}:
            devkit |= set(re.findall(r"^\s*(?:from|import) (nuscenes[\w.]*)", f.read_text(), re.M))
    for name in names + sorted(devkit):
        try:
            importlib.import_module(name)
            done += 1
        except BaseException as e:  # noqa: BLE001  a module that exits on import is a failure too
            bad.append(f"{name}: {type(e).__name__}: {e}")
    for name in ("sumolib", "sumo"):
        try:
            importlib.import_module(name)
            bad.append(f"{name} imports, but the offline node has no SUMO: the replica is not like its image")
        except ImportError:
            pass
    return done, bad


def _env_set(name: str) -> set[str]:
    return set(os.environ.get(name, "").split())


def main(argv: list[str] | None = None) -> int:
    """The subcommands of the module docstring; -> exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd, args = (argv[0], argv[1:]) if argv else ("", [])
    if cmd == "wheels" and len(args) == 2:
        lines = os.environ.get("OFFLINE_NOT_CARRIED", "").splitlines()
        not_carried = dict(line.split("\t", 1) for line in lines if line)
        try:
            bad = unmet_requirements(Path(args[0]), args[1], _env_set("OFFLINE_IMAGE_PACKAGES"), not_carried)
        except ModuleNotFoundError as e:
            print(f"offline_node: the wheels check needs {e.name!r}: pip install packaging, or set "
                  "PIP_PYTHON to a Python that has it (e.g. .venv/bin/python)", file=sys.stderr)
            return 1
        return _report(bad, "unmet requirements")
    if cmd == "world" and len(args) == 1:
        problem = world_problem(Path(args[0]))
        return _report([problem] if problem else [], "not the tests' world")
    if cmd == "size" and len(args) >= 1:
        limit = int(args[0])
        total, parts = travel_size(args[1:])
        for p, b in parts.items():
            print(f"offline_node: {p} {b / 2**20:.2f} MiB ({b} bytes)")
        print(f"offline_node: total {total / 2**20:.2f} MiB of {limit / 2**20:.2f} MiB")
        return _report(["too large to travel: ignore or carry less"] if total > limit else [], "size")
    if cmd == "env" and len(args) == 1:
        print(gpu_env(Path(args[0])))
        return 0
    if cmd == "venv" and len(args) == 1:
        extra = venv_extras(args[0], _env_set("OFFLINE_IMAGE_PACKAGES"), _env_set("OFFLINE_VENV_EXTRA_OK"))
        return _report(extra, "the replica holds packages the image lacks")
    if cmd == "imports" and not args:
        done, bad = import_failures()
        print(f"offline_node: imported {done} modules")
        return _report(bad, "import failed")
    print(__doc__, file=sys.stderr)
    return 2


def _report(problems: list[str], what: str) -> int:
    for p in problems:
        print(f"offline_node: {what}: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
