"""The point-to-point message contract of the fan-in, checked on every message a test's ranks exchange.

    with recording(folder):          # in each spawned rank, around the work
        ...                          # every dist.isend / irecv / send / recv is recorded
    assert contract_problems(folder) == []   # in the test, after the job

What NCCL needs and gloo does not check: every message is contiguous, and the i-th message rank a sends to
rank b has the same dtype and shape as the i-th receive rank b posts from rank a (NCCL ignores tags: the
protocol must be right by the order of messages alone). Each rank writes ``rank<R>.json`` (its messages
in call order) when the block ends; in a process no test code wraps (a rank the trainer starts),
``record_messages_to(folder)`` appends each message to ``rank<R>.jsonl`` as it is posted.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

_OPS = {"isend": ("send", "dst"), "send": ("send", "dst"), "irecv": ("recv", "src"), "recv": ("recv", "src")}


def _peer(args: tuple[Any, ...], kwargs: dict[str, Any], key: str) -> int:
    return int(kwargs[key] if key in kwargs else args[1])


def _install(sink: Any) -> dict[str, Any]:
    """Wrap ``torch.distributed``'s point-to-point functions so that each call is given to ``sink(entry)``
    first; -> the original functions."""
    originals = {name: getattr(dist, name) for name in _OPS}

    def wrap(name: str) -> Any:
        kind, key = _OPS[name]
        fn = originals[name]

        def recorded(tensor: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
            sink({"op": kind, "peer": _peer((tensor, *args), kwargs, key), "dtype": str(tensor.dtype),
                  "shape": list(tensor.shape), "contiguous": tensor.is_contiguous(),
                  "device": tensor.device.type})
            return fn(tensor, *args, **kwargs)

        return recorded

    for name in _OPS:
        setattr(dist, name, wrap(name))
    return originals


def _rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


@contextlib.contextmanager
def recording(folder: str | Path) -> Iterator[list[dict[str, Any]]]:
    """Record this rank's point-to-point messages (``torch.distributed``'s functions are wrapped for the
    block) and write them to ``folder/rank<R>.json`` at its end."""
    log: list[dict[str, Any]] = []
    originals = _install(log.append)
    try:
        yield log
    finally:
        for name, fn in originals.items():
            setattr(dist, name, fn)
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"rank{_rank()}.json").write_text(json.dumps(log))


def record_messages_to(folder: str | Path) -> None:
    """From now on, append every point-to-point message of this process to ``folder/rank<R>.jsonl`` (one
    JSON line each, written as it is posted: the record survives a rank that is killed)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    def sink(entry: dict[str, Any]) -> None:
        with open(folder / f"rank{_rank()}.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")

    _install(sink)


def _logs(folder: str | Path) -> dict[int, list[dict[str, Any]]]:
    """Each rank's messages under ``folder`` (``rank<R>.json`` or ``rank<R>.jsonl``)."""
    logs: dict[int, list[dict[str, Any]]] = {}
    for p in sorted(Path(folder).glob("rank*.json*")):
        text = p.read_text()
        entries = json.loads(text) if p.suffix == ".json" else [json.loads(x) for x in text.splitlines()]
        logs.setdefault(int(p.name[4:].split(".")[0]), []).extend(entries)
    return logs


def contract_problems(folder: str | Path) -> list[str]:
    """Every breach of the contract in the records under ``folder``: a non-contiguous message, a send
    without its receive (or the other way round), a dtype or shape that differs between the two sides."""
    logs = _logs(folder)
    problems = [f"rank {r} message {i} ({m['op']} with rank {m['peer']}) is not contiguous"
                for r, log in logs.items() for i, m in enumerate(log) if not m["contiguous"]]
    for src, log in logs.items():
        for dst in sorted({m["peer"] for m in log if m["op"] == "send"}):
            sends = [m for m in log if m["op"] == "send" and m["peer"] == dst]
            recvs = [m for m in logs.get(dst, []) if m["op"] == "recv" and m["peer"] == src]
            if len(sends) != len(recvs):
                problems.append(f"rank {src} sends {len(sends)} messages to rank {dst}, which posts "
                                f"{len(recvs)} receives from it")
            for i, (s, r) in enumerate(zip(sends, recvs, strict=False)):
                if (s["dtype"], s["shape"]) != (r["dtype"], r["shape"]):
                    problems.append(f"message {i} from rank {src} to rank {dst}: sent {s['dtype']} "
                                    f"{s['shape']}, received into {r['dtype']} {r['shape']}")
    for dst, log in logs.items():  # receives from a rank that sends nothing at all
        for src in sorted({m["peer"] for m in log if m["op"] == "recv"}):
            if not any(m["op"] == "send" and m["peer"] == dst for m in logs.get(src, [])):
                problems.append(f"rank {dst} receives from rank {src}, which sends it nothing")
    return problems


def message_count(folder: str | Path) -> int:
    """How many messages the records under ``folder`` hold (a contract check over none proves nothing)."""
    return sum(len(log) for log in _logs(folder).values())
