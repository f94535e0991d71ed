"""The README is checked: every command in it parses with the real parsers (no work is run), every file
and docs link in it exists, every figure it shows is in a committed results file, and it stays short."""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from launch import cli
from launch.config import load_config

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_LINES = 200
# a command a reader can paste: what the README shows in a ``bash`` block or in an inline code span
COMMAND_START = ("parallelnet ", "torchrun ", "python launch/", "python examples/", "make ", "bash launch/",
                 ".venv/bin/python ")
ENTRY_SCRIPTS = {"launch/train.py": "train", "launch/bench.py": "bench"}
# pages the README links that issue #34 adds (the public fan-in API); drop a name once its page is in
PENDING_PAGES: set[str] = set()


def _text() -> str:
    return README.read_text()


def _code_blocks(text: str) -> list[str]:
    return re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)


def _prose(text: str) -> str:
    """The README without its code blocks."""
    return re.sub(r"```[a-z]*\n.*?```", "", text, flags=re.S)


def readme_commands(text: str) -> list[str]:
    """Every command line of the README: code-block lines (``\\`` continuations joined, comments dropped)
    and inline code spans that start like a command."""
    out = []
    for block in _code_blocks(text):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip()
            if line.startswith(COMMAND_START):
                out.append(line)
    for span in re.findall(r"`([^`]+)`", _prose(text)):
        span = " ".join(span.split())
        if span.startswith(COMMAND_START):
            out.append(span)
    return out


def _parse(argv: list[str]) -> argparse.Namespace:
    """``parallelnet ARGV`` through the real parser; its error message on failure."""
    parser = cli.build_parser(argv[0] if argv and argv[0] in cli.SUBCOMMANDS else "")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            return parser.parse_args(argv)
        except SystemExit:
            message = f"`parallelnet {shlex.join(argv)}` does not parse: {err.getvalue()}"
            raise AssertionError(message) from None


def _torchrun_script_args(argv: list[str]) -> tuple[str, list[str]]:
    """(script, its arguments) of a torchrun command; torchrun's own options checked by its parser."""
    from torch.distributed.run import get_args_parser

    i = next(i for i, a in enumerate(argv) if a.endswith(".py") or a == "-m")
    script = argv[i + 1] if argv[i] == "-m" else argv[i]
    tail = argv[i + 2:] if argv[i] == "-m" else argv[i + 1:]
    get_args_parser().parse_args(argv[:i] + [script, *tail])
    return script, tail


def _check_example(line: str, script: str, args: list[str]) -> None:
    """An example script exists under ``examples/`` and its ``--help`` names every flag ``args`` gives."""
    assert script.startswith("examples/") and (ROOT / script).is_file(), f"`{line}`: no example {script}"
    flags = [a.split("=", 1)[0] for a in args if a.startswith("--")]
    if flags:
        help_text = subprocess.run([sys.executable, str(ROOT / script), "--help"], capture_output=True,
                                   text=True, timeout=60, check=True).stdout
        assert all(f in help_text for f in flags), f"`{line}`: {script} --help lacks one of {flags}"


def check_command(line: str) -> None:
    """The command parses as the project's parsers read it (and a ``--config``/``--set`` pair loads);
    ``AssertionError`` naming what does not."""
    argv = shlex.split(line)
    head = argv[0]
    if head == "make":
        targets = re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), flags=re.M)
        assert argv[1] in targets, f"`{line}`: no Makefile target {argv[1]!r}"
        return
    if head == "bash":
        assert (ROOT / argv[1]).is_file(), f"`{line}`: {argv[1]} does not exist"
        return
    if head.endswith("python") and argv[1:3] == ["-m", "pytest"]:
        paths = [a for a in argv[3:] if not a.startswith("-")]
        assert all((ROOT / p.split("::")[0]).exists() for p in paths), f"`{line}`: a test path is missing"
        return
    if head == "torchrun":
        script, rest = _torchrun_script_args(argv[1:])
        if script not in ENTRY_SCRIPTS and script.endswith(".py"):
            return _check_example(line, script, rest)
        argv = [ENTRY_SCRIPTS.get(script, "") or rest.pop(0), *rest]
    elif head == "python":
        if argv[1] not in ENTRY_SCRIPTS:
            return _check_example(line, argv[1], argv[2:])
        argv = [ENTRY_SCRIPTS[argv[1]], *argv[2:]]
    else:
        assert head == "parallelnet", f"`{line}`: not a command the README may show"
        argv = argv[1:]
    args = _parse(argv)
    if getattr(args, "command", None) == "train" and args.config:
        load_config(args.config, list(args.overrides or []))  # --set keys of this preset exist


def test_readme_is_short_and_has_a_picture() -> None:
    text = _text()
    assert len(text.splitlines()) <= MAX_LINES
    assert re.search(r"!\[[^\]]*\]\(docs/figures/[\w.-]+\.png\)", text), "one picture near the top"
    first = text.splitlines()[:6]
    assert any("make demo" in line for line in first) and any("make test" in line for line in first)


def test_every_readme_command_parses() -> None:
    commands = readme_commands(_text())
    assert len(commands) >= 10, commands
    for line in commands:
        check_command(line)


def test_the_check_fails_on_a_bad_flag_or_setting() -> None:
    """The check can fail: an unknown flag, a subcommand that does not exist, an unknown setting."""
    for bad in ("parallelnet train --config quick --no-such-flag",
                "parallelnet trian --config quick",
                "parallelnet train --config quick --set train.no_such_setting=1",
                "torchrun --nproc_per_node 4 launch/train.py --confgi paper",
                "make deploy"):
        with pytest.raises(Exception):  # noqa: B017 - AssertionError or the config's own error
            check_command(bad)
    assert readme_commands("run `parallelnet demo --fresh` or\n```bash\nmake demo  # all\n```\n") == [
        "make demo", "parallelnet demo --fresh"]


def test_readme_names_every_subcommand() -> None:
    prose = _prose(_text())
    assert [n for n in cli.SUBCOMMANDS if f"`{n}`" not in prose] == []


def _anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a page's headings."""
    out = set()
    for heading in re.findall(r"^#+ (.+)$", markdown, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        out.add(slug)
    return out


def test_every_link_and_named_file_exists() -> None:
    text = _text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        path, _, anchor = link.partition("#")
        if path in PENDING_PAGES and not (ROOT / path).exists():
            continue
        assert (ROOT / path).exists(), f"README links {link}, which does not exist"
        if anchor:
            assert anchor in _anchors((ROOT / path).read_text()), f"{path} has no heading #{anchor}"
    for name in re.findall(r"`((?:docs|launch|tests|data|fusion|parallel_backbones)/[\w./-]+)`", text):
        assert (ROOT / name).exists(), f"README names {name}, which does not exist"


def _committed_results() -> str:
    files = subprocess.run(["git", "ls-files", "docs/results"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    return "\n".join((ROOT / f).read_text() for f in files if f.endswith((".md", ".json", ".jsonl")))


def readme_figures(text: str) -> list[str]:
    """Every decimal figure of the README's prose and tables (code, links and version names left out)."""
    prose = re.sub(r"`[^`]*`|\]\([^)]*\)|v\d+\.\d+", " ", _prose(text))
    return re.findall(r"(?<![\w.])\d+\.\d+(?![\d.])", prose)


def test_every_figure_is_in_a_committed_results_file() -> None:
    results = _committed_results()
    figures = readme_figures(_text())
    assert len(figures) >= 30, figures
    missing = sorted({f for f in figures if not re.search(rf"(?<![\d.]){re.escape(f)}(?!\d)", results)})
    assert missing == [], f"README figures in no committed file under docs/results: {missing}"
    assert readme_figures("MTP 1.945 (`v1.0-mini`, 0.5 s) [x](a/b1.2.md) v1.3") == ["1.945", "0.5"]
