"""What the ranks that the trainer starts did, seen from a test: a dataset wrapper that instruments the
process it is unpickled in.

    data = Recorded(train_set, folder)                  # pickled to every rank by launch()
    train(cfg, out, data, val_set, nproc=3)
    contract_problems(folder / "messages")              # every point-to-point message of every rank
    compiled(folder)    # {rank: [(module type, mode), ...]}: what nn.Module.compile was called on
    built(folder)       # {rank: [(split, layers), ...]}: the datasets each rank built for itself

In the rank, unpickling the wrapper (before the engine exists) records each message
(``tests/message_contract.py``), records each ``nn.Module.compile`` call and skips it (the stages stay
eager: the run equals an eager one, and no compiler runs on the CPU), and records the branch layers of
each dataset ``launch.training.build`` builds. Records are appended as they happen (one JSON line each), so
a killed rank leaves what it did.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from torch import nn
from torch.utils.data import Dataset

from tests.message_contract import record_messages_to

_INSTALLED: set[str] = set()


def _rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_initialized() else int(os.environ.get("RANK", "0"))


def _append(folder: Path, entry: Any) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"rank{_rank()}.jsonl", "a") as f:
        f.write(json.dumps(entry) + "\n")


def _install(folder: Path) -> None:
    """Instrument this process (once per folder)."""
    if str(folder) in _INSTALLED:
        return
    _INSTALLED.add(str(folder))
    record_messages_to(folder / "messages")

    def compile_recorded(self: nn.Module, *args: Any, **kwargs: Any) -> None:
        _append(folder / "compile", [type(self).__name__, kwargs.get("mode")])

    nn.Module.compile = compile_recorded  # type: ignore[method-assign]
    import launch.training.build as build

    real = build.build_dataset

    def build_recorded(cfg: Any, split: str, *args: Any, **kwargs: Any) -> Dataset:
        _append(folder / "datasets", [split, list(kwargs.get("branch_layers") or cfg.model.branch_layers)])
        return real(cfg, split, *args, **kwargs)

    build.build_dataset = build_recorded


class Recorded(Dataset):
    """``base`` unchanged; every process that unpickles it records into ``folder`` (see the module)."""

    def __init__(self, base: Dataset, folder: Path) -> None:
        self.base, self.folder = base, str(folder)

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        _install(Path(self.folder))

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> Any:
        return self.base[i]

    def __getitems__(self, rows: list[int]) -> list[Any]:
        return self.base.__getitems__(rows)  # type: ignore[attr-defined]


def _read(folder: Path) -> dict[int, list[Any]]:
    return {int(p.name[4:].split(".")[0]): [tuple(json.loads(x)) for x in p.read_text().splitlines()]
            for p in sorted(folder.glob("rank*.jsonl"))}


def compiled(folder: Path) -> dict[int, list[tuple[str, str | None]]]:
    """Each rank's ``nn.Module.compile`` calls: (module type, mode)."""
    return _read(Path(folder) / "compile")


def built(folder: Path) -> dict[int, list[tuple[str, list[str]]]]:
    """The datasets each rank built: (split, branch layers)."""
    return _read(Path(folder) / "datasets")
