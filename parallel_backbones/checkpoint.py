"""Single-file, layout-independent checkpoints.

A checkpoint is one ``torch.save`` file holding a dict:

- ``format``: ``CHECKPOINT_FORMAT``;
- ``arch``: the model config as a dict (``dataclasses.asdict(ModelConfig)``), checked on load;
- ``model``: the model's own state_dict (ParallelNet: ``branches.{i}.*``, ``fusion.*``);
- ``optimizer``: ``{"state": {param_name: {...}}, "param_groups": [{..., "params": [param_name, ...]}]}``,
  keyed by parameter **name**, so a process holding any subset of the parameters (one branch, the fusion)
  can load its part, and a single-process run can load what a distributed run saved and vice versa;
- ``step``, ``epoch``, ``rng`` (torch / numpy / python states and the CUDA state of the saving process's
  device), ``sampler`` (data-order state),
  and ``extra`` (anything else the trainer keeps, e.g. the best validation value).

Files are written to a temporary name in the same folder, flushed, and renamed, so a crash never leaves
a half-written file under the final name; ``save_keeping_previous`` keeps the file it replaces as an older
one, and ``read_newest`` reads the newest of several that is complete. ``load_checkpoint`` uses
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import io
import os
import random
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from data.atomic import atomic_open, atomic_path

CHECKPOINT_FORMAT = "parallelnet-checkpoint/1"
# model-config fields that checkpoints of older versions carry in ``arch`` and that are no architecture
# (``branch_executor`` is the ``[gpu]`` table's now): dropped on read, so those checkpoints load unchanged
LEGACY_ARCH_FIELDS = ("branch_executor",)
# model-config fields added after checkpoints were written, with the value every older checkpoint had:
# filled in on read, so those checkpoints load unchanged
ADDED_ARCH_FIELDS: dict[str, Any] = {"num_candidates": 0}
# model settings that change how the trained weights are read out at inference, not the weights: a
# checkpoint loads whatever they are (and whether it recorded them)
INFERENCE_FIELDS = ("fusion_readout", "fusion_radius")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used here (wrong format, other architecture, damaged file)."""


# --------------------------------------------------------------------------------------------- optimizer
def optimizer_state_by_name(optimizer: torch.optim.Optimizer,
                            named_parameters: Iterable[tuple[str, nn.Parameter]]) -> dict[str, Any]:
    """The optimizer's state_dict with parameter indices replaced by parameter names."""
    name_of = {id(p): n for n, p in named_parameters}
    sd = optimizer.state_dict()
    index_to_name: dict[int, str] = {}
    groups = []
    for group, sd_group in zip(optimizer.param_groups, sd["param_groups"], strict=True):
        names = []
        for p, idx in zip(group["params"], sd_group["params"], strict=True):
            if id(p) not in name_of:
                raise CheckpointError("the optimizer holds a parameter that is not among the named "
                                      "parameters")
            index_to_name[idx] = name_of[id(p)]
            names.append(name_of[id(p)])
        groups.append({**{k: v for k, v in sd_group.items() if k != "params"}, "params": names})
    state = {index_to_name[i]: s for i, s in sd["state"].items()}
    return {"state": state, "param_groups": groups}


def load_optimizer_state_by_name(optimizer: torch.optim.Optimizer, saved: Mapping[str, Any],
                                 named_parameters: Iterable[tuple[str, nn.Parameter]]) -> None:
    """Load a name-keyed optimizer state into ``optimizer`` (which may hold a subset of the parameters).

    Group hyper-parameters come from the saved group that holds the optimizer group's first parameter.
    """
    name_of = {id(p): n for n, p in named_parameters}
    group_of_name = {n: g for g in saved["param_groups"] for n in g["params"]}
    sd_groups, state, idx = [], {}, 0
    for group in optimizer.param_groups:
        names = [name_of[id(p)] for p in group["params"]]
        missing = [n for n in names if n not in group_of_name]
        if missing:
            raise CheckpointError(f"the checkpoint's optimizer state has no entry for {missing[:3]} "
                                  f"(and {max(0, len(missing) - 3)} more); it was saved for another model")
        saved_group = group_of_name[names[0]]
        params = []
        for n in names:
            if n in saved["state"]:
                state[idx] = saved["state"][n]
            params.append(idx)
            idx += 1
        sd_groups.append({**{k: v for k, v in saved_group.items() if k != "params"}, "params": params})
    optimizer.load_state_dict({"state": state, "param_groups": sd_groups})


# --------------------------------------------------------------------------------------------------- RNG
def rng_state() -> dict[str, Any]:
    """torch, CUDA, numpy and python RNG states as weights_only-loadable values."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": {"version": py_version, "internal": list(py_internal), "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()  # this process's device only: loads under any layout
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(cuda_rng_state_for_this_device(state["cuda"]))


def cuda_rng_state_for_this_device(saved: Any) -> torch.Tensor:
    """The saved CUDA generator state this process's current device takes: the one state a checkpoint
    holds, or, from an older checkpoint that saved one state per visible device (``get_rng_state_all``),
    the current device's entry (entry 0 when fewer devices were visible then), so that a checkpoint
    written with 4 visible GPUs resumes with 1 or under another ``CUDA_VISIBLE_DEVICES``."""
    if isinstance(saved, list | tuple):
        index = torch.cuda.current_device()
        return saved[index] if index < len(saved) else saved[0]
    return saved


# ---------------------------------------------------------------------------------------------- save/load
def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to a temporary file next to ``path``, fsync, then rename onto ``path``. The object is
    serialized in memory first and written with plain writes, so that a full disk, a file size limit or a
    read-only folder raises ``OSError`` with its ``errno`` (not torch's writer's ``RuntimeError``)."""
    path = Path(path)
    data = _serialized(obj)
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return path


def save_keeping_previous(obj: Any, path: str | Path, previous: str | Path) -> Path:
    """Write ``obj`` to ``path`` as :func:`atomic_torch_save` does, keeping the file ``path`` held before as
    ``previous`` (replacing an older one): both complete at every moment, since the old file is linked to
    ``previous`` before the new one, fully written and fsynced, is renamed onto ``path``. A failed write
    leaves both as they were."""
    path, previous = Path(path), Path(previous)
    data = _serialized(obj)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if path.is_file():
            _keep_as(path, previous)
    return path


def _serialized(obj: Any) -> memoryview:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getbuffer()


def _keep_as(path: Path, previous: Path) -> None:
    """``previous`` becomes ``path``'s file (a hard link, renamed into place: ``path`` stays); where the file
    system has no hard links, ``path`` is renamed (until the caller's rename, only ``previous`` exists)."""
    link = previous.with_name(f".{previous.name}.link.tmp")
    link.unlink(missing_ok=True)
    try:
        os.link(path, link)
    except OSError:
        os.replace(path, previous)
        return
    os.replace(link, previous)


def make_checkpoint(model: nn.Module | None, arch: Mapping[str, Any],
                    optimizer: torch.optim.Optimizer | None = None, step: int = 0, epoch: int = 0,
                    sampler: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None,
                    model_state: Mapping[str, Any] | None = None,
                    optimizer_state: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint dict. ``model_state`` / ``optimizer_state`` (name-keyed) may be given ready-made,
    e.g. by an ``Engine`` that gathered them from several processes (``model`` is then not needed)."""
    if model_state is None:
        if model is None:
            raise ValueError("make_checkpoint needs the model or its model_state")
        model_state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    if optimizer_state is None and optimizer is not None:
        if model is None:
            raise ValueError("make_checkpoint needs the model to name the optimizer's parameters")
        optimizer_state = optimizer_state_by_name(optimizer, model.named_parameters())
    return {"format": CHECKPOINT_FORMAT, "arch": dict(arch), "model": dict(model_state),
            "optimizer": optimizer_state, "step": int(step), "epoch": int(epoch), "rng": rng_state(),
            "sampler": dict(sampler or {}), "extra": dict(extra or {})}


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and format-check a checkpoint file with ``torch.load(weights_only=True)`` onto the CPU."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        # one line: torch's own message runs over many lines (and the cause stays chained)
        raise CheckpointError(f"{path} is not a readable checkpoint ({type(e).__name__}); it may be "
                              "truncated or from another program: use another checkpoint or start a new "
                              "run") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        fmt = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path} has format {fmt!r}, expected {CHECKPOINT_FORMAT!r}")
    for key in LEGACY_ARCH_FIELDS:  # written by older versions; not architecture
        ckpt["arch"].pop(key, None)
    for key, value in ADDED_ARCH_FIELDS.items():  # older versions did not write it: they had this value
        ckpt["arch"].setdefault(key, value)
    return ckpt


def read_newest(paths: Sequence[str | Path]) -> tuple[dict[str, Any], Path, list[str]]:
    """The first of ``paths`` (newest first) that :func:`read_checkpoint` reads -> (the checkpoint, its
    path, why each path before it could not be read, one line each). When none reads, the first path's
    error (``FileNotFoundError`` or ``CheckpointError``) is raised."""
    skipped: list[str] = []
    first: Exception | None = None
    for path in paths:
        try:
            return read_checkpoint(path), Path(path), skipped
        except (FileNotFoundError, CheckpointError) as e:
            skipped.append(str(e))
            first = first or e
    assert first is not None, "read_newest needs at least one path"
    raise first


def check_arch(saved: Mapping[str, Any], expected: Mapping[str, Any],
               path: str | Path = "checkpoint") -> None:
    """Raise ``CheckpointError`` naming every architecture field that differs (``INFERENCE_FIELDS`` aside)."""
    keys = sorted((set(saved) | set(expected)) - set(INFERENCE_FIELDS))
    diff = [f"{k}: checkpoint {saved.get(k, '<missing>')!r} vs model {expected.get(k, '<missing>')!r}"
            for k in keys if saved.get(k) != expected.get(k)]
    if diff:
        raise CheckpointError(f"{path} was saved for another architecture ({'; '.join(diff)}). "
                              "Build the model from the checkpoint's own config "
                              "(launch.training.build.load_run_model) or pass the matching model settings")


def load_checkpoint(path: str | Path, model: nn.Module | None = None, arch: Mapping[str, Any] | None = None,
                    optimizer: torch.optim.Optimizer | None = None,
                    restore_rng: bool = False) -> dict[str, Any]:
    """Read ``path``; check ``arch`` against the saved one; load weights into ``model`` and the
    name-keyed optimizer state into ``optimizer`` (both optional); optionally restore the RNG states.
    Returns the checkpoint dict."""
    ckpt = read_checkpoint(path)
    if arch is not None:
        check_arch(ckpt["arch"], arch, path)
    if model is not None:
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise CheckpointError(f"{path}: weights do not fit the model ({e})") from None
    if optimizer is not None:
        if ckpt.get("optimizer") is None:
            raise CheckpointError(f"{path} holds no optimizer state (it was saved for inference only)")
        assert model is not None, "loading optimizer state needs the model (for the parameter names)"
        load_optimizer_state_by_name(optimizer, ckpt["optimizer"], model.named_parameters())
    if restore_rng:
        set_rng_state(ckpt["rng"])
    return ckpt


@contextlib.contextmanager
def preserved_rng() -> Iterator[None]:
    """Run a block without changing any RNG state (validation must not shift the training RNG)."""
    state = rng_state()
    try:
        yield
    finally:
        set_rng_state(state)
