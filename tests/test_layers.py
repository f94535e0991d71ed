"""Layers only look down (docs/architecture.md), read from the source: every import statement of every
module, those inside functions included, and ``importlib.import_module("...")`` calls.

- ``data/`` and ``fusion/`` import nothing from ``parallel_backbones/`` or ``launch/``;
- ``parallel_backbones/`` imports nothing from ``launch/``;
- the model modules (branch, model, baselines, executors, config, engine) import no ``torch.distributed``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MODEL_MODULES = ("branch", "model", "baselines", "executors", "config", "engine")


def imported_modules(path: Path) -> set[str]:
    """Every module name ``path`` imports (``from a.b import c`` gives ``a.b`` and ``a.b.c``)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute | ast.Name)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names.add(node.args[0].value)
    return names


def _hits(package: str, forbidden: tuple[str, ...]) -> list[str]:
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in sorted(imported_modules(path)):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                out.append(f"{path.relative_to(ROOT)} imports {name}")
    return out


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [("data", ("parallel_backbones", "launch")), ("fusion", ("parallel_backbones", "launch")),
     ("parallel_backbones", ("launch",))],
)
def test_lower_floors_never_import_higher_ones(package: str, forbidden: tuple[str, ...]) -> None:
    assert _hits(package, forbidden) == []


def test_model_modules_import_no_torch_distributed() -> None:
    bad = []
    for name in MODEL_MODULES:
        path = ROOT / "parallel_backbones" / f"{name}.py"
        bad += [f"{name}.py imports {m}" for m in imported_modules(path) if m.startswith("torch.distributed")]
    assert bad == []


def test_the_walk_sees_imports_inside_functions(tmp_path: Path) -> None:
    """The checks above can fail: a function-level import of the top floor is found."""
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef g():\n    from launch import trainer\n    import importlib\n"
                 "    return importlib.import_module('launch.fit')\n")
    assert {"os", "launch", "launch.trainer", "launch.fit"} <= imported_modules(f)
    assert "torch.distributed" in imported_modules(ROOT / "parallel_backbones" / "fanin.py")


# ------------------------------------------------------------------------------- the top floor, by rank
SOURCE = ("launch", "data", "fusion", "parallel_backbones")
# launch/ by concern, highest rank first: a module imports modules of its own rank or lower ones only
LAUNCH_RANKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("entry points", ("launch.cli", "launch.train", "launch.bench")),
    ("commands", ("launch.commands",)),
    ("experiments and benchmarks", ("launch.experiments", "launch.benchmarks")),
    ("evaluation", ("launch.evaluation",)),
    ("training", ("launch.training",)),
    ("config", ("launch.config", "launch.settings")),
    ("runs", ("launch.runs", "launch.console", "launch")),
)
# names only a run folder has (a generic summary.json may be another folder's)
RUN_FOLDER_NAMES = {"config.toml", "metrics.jsonl", "best.pt", "last.pt", "eval", "submission.json"}
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 60
TABLES_OF_DATA = ("add_arguments",)  # argparse option tables may be longer


def _modules() -> dict[str, Path]:
    """Every module of the source packages: dotted name -> file."""
    out = {}
    for package in SOURCE:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _import_nodes(path: Path) -> list[tuple[str, list[str]]]:
    """(absolute module, imported names) of every ``import``/``from`` statement of ``path`` (relative
    imports resolved; ``import_module("...")`` calls as modules)."""
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    package = name.rsplit(".", 1)[0] if not name.endswith("__init__") else name[: -len(".__init__")]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            out.append((base, [alias.name for alias in node.names]))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) ==
              "import_module" and node.args and isinstance(node.args[0], ast.Constant)):
            out.append((str(node.args[0].value), []))
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the source modules it imports (``from a import b`` names ``a.b`` when that is a module)."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        for base, names in _import_nodes(path):
            subs = [f"{base}.{n}" for n in names if f"{base}.{n}" in modules]
            if subs:
                graph[mod].update(subs)
            if base in modules and len(subs) < len(names) or (base in modules and not names):
                graph[mod].add(base)
        graph[mod].discard(mod)
    return graph


def _rank(module: str) -> int | None:
    """The index in ``LAUNCH_RANKS`` of a ``launch`` module (0 = highest), ``None`` outside launch/."""
    best = None
    for i, (_, prefixes) in enumerate(LAUNCH_RANKS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    return None if best is None else best[0]


def test_launch_imports_only_point_down() -> None:
    graph = import_graph()
    bad = []
    for mod, deps in sorted(graph.items()):
        r = _rank(mod)
        if r is None:
            continue
        assert r is not None and mod.startswith("launch"), mod
        for dep in sorted(deps):
            d = _rank(dep)
            if d is not None and d < r:
                bad.append(f"{mod} ({LAUNCH_RANKS[r][0]}) imports {dep} ({LAUNCH_RANKS[d][0]})")
    assert bad == []
    unranked = [m for m in graph if m.startswith("launch.") and _rank(m) in (None, len(LAUNCH_RANKS) - 1)
                and m not in ("launch.runs", "launch.console")]
    assert unranked == [], "every launch module has a rank of its own"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected parts with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                out.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle() -> None:
    graph = import_graph()
    assert _cycles(graph) == []


def test_the_walk_finds_a_circle_and_an_upward_import() -> None:
    """The two checks above can fail."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _rank("launch.training.fit") > _rank("launch.commands.train")
    assert _rank("launch.runs") > _rank("launch.config") > _rank("launch.training.fit")


def test_no_private_name_is_imported_from_another_module() -> None:
    bad = []
    for mod, path in _modules().items():
        for base, names in _import_nodes(path):
            bad += [f"{mod} imports {base}.{n}" for n in names
                    if n.startswith("_") and not n.startswith("__")]
    assert bad == []


def test_files_and_functions_read_in_one_sitting() -> None:
    sizes = {p: len(p.read_text().splitlines()) for p in _modules().values()}
    long_files = [f"{p.relative_to(ROOT)}: {n} lines" for p, n in sizes.items() if n > MAX_FILE_LINES]
    assert long_files == []
    long_functions = []
    for path in sorted((ROOT / "launch").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name not in TABLES_OF_DATA:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert long_functions == []


def test_only_launch_runs_builds_a_run_folder_path() -> None:
    """``RUN / "last.pt"``, ``RUN / "eval"``, ``RUN / f"{which}.pt"``: only ``launch/runs.py`` spells them."""
    bad = []
    for path in sorted((ROOT / "launch").rglob("*.py")):
        if path == ROOT / "launch" / "runs.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div)):
                continue
            right = node.right
            spelled = (isinstance(right, ast.Constant) and right.value in RUN_FOLDER_NAMES) or (
                isinstance(right, ast.JoinedStr) and isinstance(right.values[-1], ast.Constant)
                and str(right.values[-1].value).endswith(".pt"))
            if spelled:
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert bad == []
