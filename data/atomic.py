"""Atomic file writes: the one helper every file this project writes goes through.

    with atomic_path(path) as tmp:          # write tmp by any means (np.savez, savefig, open_memmap, ...)
        ...
    atomic_write_text(path, text)
    atomic_write_json(path, obj, indent=2)
    with atomic_open(path, "wb") as f:      # torch.save(obj, f)
        ...

A file is written under a temporary name in its own folder, flushed to disk (``fsync``) and renamed onto
``path`` only when complete (``os.replace``, atomic on POSIX), so a crash or an error never leaves a
half-written file under the final name; on an error the temporary file is removed. ``atomic_dir`` does the
same for a folder of files that must appear together; ``append_jsonl`` / ``read_jsonl`` keep an append-only
log whose last line, cut short by a kill, is never read as a record; ``describe_write_error`` says in one
line why a write failed and what to do.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path`` (``suffix`` lets writers that look at the extension, such as
    ``np.save``, keep it); when the block ends without an error the file is fsynced and renamed onto
    ``path``, otherwise removed. Creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # what open() would give the file, not mkstemp's owner-only 0600
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """``open(path, mode)`` of a temporary file that replaces ``path`` when the block succeeds."""
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = None) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically."""
    with atomic_open(path, "w") as f:
        json.dump(obj, f, indent=indent)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """A temporary sibling folder that replaces the folder ``path`` (and whatever it held) when the block
    succeeds, so a folder that exists is complete; on an error it is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        for f in tmp.rglob("*"):
            if f.is_file():
                _fsync(f)
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------- append-only logs
def append_jsonl(path: str | Path, record: dict[str, Any]) -> None:
    """Append ``record`` to the JSON-lines log ``path`` as one line, in one ``write`` (``O_APPEND``).

    A log cannot be rewritten for every record, so a kill may cut the last write short; such a line lacks
    its ``\\n`` and :func:`read_jsonl` never returns it as a record."""
    data = (json.dumps(record) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        written = os.write(fd, data)
        while written < len(data):
            written += os.write(fd, data[written:])
    finally:
        os.close(fd)


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines log written by :func:`append_jsonl`: every complete line (ending in
    ``\\n``); a last line without one is a write cut short (a killed or still running writer) and is left
    out. A complete line that is not JSON is damage, not a cut write: ``ValueError`` naming the line."""
    text = Path(path).read_text()
    lines = text.split("\n")[:-1]  # the part after the last "\n" is incomplete (or empty)
    records = []
    for no, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{no} is not a JSON record ({err.msg}); the log is damaged") from None
    return records


def remove_temporaries(folder: str | Path, names: list[str]) -> list[Path]:
    """Remove the temporary files :func:`atomic_path` left in ``folder`` for the files ``names`` (a process
    killed while writing cannot remove its own); call it only where no other process writes those files
    (a run folder, by its one writer when the run starts). -> the files removed."""
    removed = []
    for name in names:
        for tmp in Path(folder).glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


# ------------------------------------------------------------------------------------- failed writes
_WRITE_FIXES = {
    errno.ENOSPC: "the disk is full: free space on it or write to another disk",
    errno.EDQUOT: "the disk quota is spent: free space or write to another disk",
    errno.EFBIG: "the file size limit is reached (`ulimit -f`): raise it or write elsewhere",
    errno.EROFS: "the file system is read-only: write to a writable folder",
    errno.EACCES: "no permission to write there: make the folder writable or write elsewhere",
    errno.EPERM: "no permission to write there: make the folder writable or write elsewhere",
}


class WriteFailed(OSError):
    """A file that could not be written; the message is one line naming the file, the error and the fix
    (``describe_write_error``). What was under the file's name before is intact."""


def describe_write_error(err: OSError, path: str | Path, then: str = "") -> WriteFailed:
    """``err`` (raised writing ``path``) as a :class:`WriteFailed` of one line: ``cannot write PATH: the
    error (ERRNO NAME); the fix``, and ``then`` (what the caller's user does next) after it."""
    name = errno.errorcode.get(err.errno or 0, "")
    what = " ".join((err.strerror or str(err) or type(err).__name__).split())
    fix = _WRITE_FIXES.get(err.errno or 0, "check the disk and the folder")
    return WriteFailed(f"cannot write {path}: {what}{f' ({name})' if name else ''}; {fix}"
                       + (f"; {then}" if then else ""))


def final_name(path: str | Path) -> Path:
    """The file or folder a temporary path of :func:`atomic_path` / :func:`atomic_dir` stands for (the
    path itself when it is none): ``RUN/.last.pt.k2j4_x9a.tmp`` -> ``RUN/last.pt``."""
    import re

    parts = [re.sub(r"^\.(.+?)\.[a-z0-9_]{8}(\.[^/]*)?$", r"\1", p) for p in Path(path).parts]
    return Path(*parts)
