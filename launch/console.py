"""The commands' terminal: ``stdout`` for tables and progress lines, ``stderr`` for errors, and ``fail``,
which prints an error as the one unbroken line a command ends with and returns its exit code.

    return fail("evaluate", err)      # "evaluate: <message>" on stderr, exit code 2
"""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape

stdout = Console()
stderr = Console(stderr=True, soft_wrap=True)  # an error is one unbroken line


def one_line(message: object) -> str:
    """``message`` as text on one line (runs of whitespace, newlines included, become one space)."""
    return " ".join(str(message).split())


def fail(label: str, err: BaseException | str, code: int = 2, console: Console | None = None) -> int:
    """Print ``label: message`` (``label`` in red; the message taken literally, no markup) on ``console``
    (default: ``stderr``); -> ``code``."""
    (console or stderr).print(f"[bold red]{label}:[/] {escape(one_line(err))}", highlight=False)
    return code
