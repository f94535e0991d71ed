"""The house rules (docs/architecture.md), read from the source of every package.

1. ``data/`` and ``fusion/`` import nothing from ``parallel_backbones/`` or ``launch/``,
   ``parallel_backbones/`` nothing from ``launch/``; the model modules import no ``torch.distributed``;
2. inside ``launch/`` imports only point down (``LAUNCH_RANKS``), and no import circle anywhere;
3. no ``_private`` name is imported from another module;
4. files under 500 lines, functions under 60 (argparse builders aside), module docstrings at most 25;
5. only ``launch/runs.py`` builds a run-folder path (``run / "last.pt"``, ``Path(run, "eval")``,
   ``run.joinpath("best.pt")``, ``os.path.join``).

Each rule is a function of a source root returning its findings, so ``test_each_rule_flags_a_broken_house``
can show every rule failing on a small package built in a temporary folder. Imports are read with ``ast``:
every statement, those inside functions included, and ``importlib.import_module("...")`` calls.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ("launch", "data", "fusion", "parallel_backbones")
FLOORS = {"data": ("parallel_backbones", "launch"), "fusion": ("parallel_backbones", "launch"),
          "parallel_backbones": ("launch",)}
MODEL_MODULES = ("branch", "model", "baselines", "executors", "config", "engine")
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
UNRANKED_OK = ("launch.runs", "launch.console")
# names only a run folder has (a generic summary.json may be another folder's)
RUN_FOLDER_NAMES = {"config.toml", "metrics.jsonl", "best.pt", "last.pt", "eval", "submission.json"}
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 60
MAX_DOCSTRING_LINES = 25
TABLES_OF_DATA = ("add_arguments",)  # argparse option tables may be longer


# ------------------------------------------------------------------------------------------ the walk
def modules(root: Path) -> dict[str, Path]:
    """Every module of the source packages under ``root``: dotted name -> file."""
    out = {}
    for package in SOURCE:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_import_module(node: ast.AST) -> bool:
    return (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) ==
            "import_module" and bool(node.args) and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str))


def import_nodes(root: Path, path: Path) -> list[tuple[str, list[str]]]:
    """(absolute module, imported names) of every import of ``path`` (relative imports resolved)."""
    name = ".".join(path.relative_to(root).with_suffix("").parts)
    package = name[: -len(".__init__")] if name.endswith("__init__") else name.rsplit(".", 1)[0]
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
        elif _is_import_module(node):
            out.append((node.args[0].value, []))
    return out


def imported_names(root: Path, path: Path) -> set[str]:
    """Every dotted name ``path`` imports (``from a.b import c`` gives ``a.b`` and ``a.b.c``)."""
    names = set()
    for base, imported in import_nodes(root, path):
        names.add(base)
        names.update(f"{base}.{n}" for n in imported)
    return names


def import_graph(root: Path) -> dict[str, set[str]]:
    """module -> the source modules it imports (``from a import b`` names ``a.b`` when that is a module)."""
    mods = modules(root)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        for base, names in import_nodes(root, path):
            subs = [f"{base}.{n}" for n in names if f"{base}.{n}" in mods]
            graph[mod].update(subs)
            if base in mods and (not names or len(subs) < len(names)):
                graph[mod].add(base)
        graph[mod].discard(mod)
    return graph


# ------------------------------------------------------------------------------------------ the rules
def upward_imports(root: Path) -> list[str]:
    """Rule 1: a lower floor importing a higher one, or a model module importing torch.distributed."""
    bad = []
    for mod, path in modules(root).items():
        forbidden = FLOORS.get(mod.split(".")[0], ())
        if mod.split(".")[0] == "parallel_backbones" and mod.split(".")[-1] in MODEL_MODULES:
            forbidden = (*forbidden, "torch.distributed")
        bad += [f"{mod} imports {name}" for name in sorted(imported_names(root, path))
                if any(name == f or name.startswith(f + ".") for f in forbidden)]
    return bad


def rank(module: str) -> int | None:
    """The index in ``LAUNCH_RANKS`` of a ``launch`` module (0 = highest), ``None`` outside launch/."""
    best = None
    for i, (_, prefixes) in enumerate(LAUNCH_RANKS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    return None if best is None else best[0]


def launch_upward_imports(root: Path) -> list[str]:
    """Rule 2a: a ``launch`` module importing one of a higher rank, or a module with no rank of its own."""
    bad = []
    for mod, deps in sorted(import_graph(root).items()):
        r = rank(mod)
        if r is None:
            continue
        if r == len(LAUNCH_RANKS) - 1 and mod != "launch" and mod not in UNRANKED_OK:
            bad.append(f"{mod} has no rank of its own")
        for dep in sorted(deps):
            d = rank(dep)
            if d is not None and d < r:
                bad.append(f"{mod} ({LAUNCH_RANKS[r][0]}) imports {dep} ({LAUNCH_RANKS[d][0]})")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Rule 2b: the strongly connected parts with more than one module (Tarjan)."""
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
            while not part or part[-1] != v:
                part.append(stack.pop())
                on.discard(part[-1])
            if len(part) > 1:
                out.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def private_imports(root: Path) -> list[str]:
    """Rule 3: ``from a import _b`` anywhere in the source."""
    return [f"{mod} imports {base}.{n}" for mod, path in modules(root).items()
            for base, names in import_nodes(root, path) for n in names
            if n.startswith("_") and not n.startswith("__")]


def long_files(root: Path) -> list[str]:
    """Rule 4a: files over ``MAX_FILE_LINES``."""
    sizes = {p: len(p.read_text().splitlines()) for p in modules(root).values()}
    return [f"{p.relative_to(root)}: {n} lines" for p, n in sizes.items() if n > MAX_FILE_LINES]


def long_functions(root: Path) -> list[str]:
    """Rule 4b: functions (nested ones too) over ``MAX_FUNCTION_LINES``, argparse builders aside."""
    bad = []
    for path in modules(root).values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name not in TABLES_OF_DATA:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    bad.append(f"{path.relative_to(root)}:{node.lineno} {node.name}: {n} lines")
    return bad


def long_docstrings(root: Path) -> list[str]:
    """Rule 4c: module docstrings over ``MAX_DOCSTRING_LINES`` lines, quotes included."""
    bad = []
    for path in modules(root).values():
        body = ast.parse(path.read_text()).body
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            n = body[0].end_lineno - body[0].lineno + 1
            if n > MAX_DOCSTRING_LINES:
                bad.append(f"{path.relative_to(root)}: a {n}-line module docstring")
    return bad


def _names_a_run_file(node: ast.AST) -> bool:
    """``"last.pt"``, ``"eval"``, ... or an f-string ending in ``.pt``."""
    return (isinstance(node, ast.Constant) and node.value in RUN_FOLDER_NAMES) or (
        isinstance(node, ast.JoinedStr) and bool(node.values) and isinstance(node.values[-1], ast.Constant)
        and str(node.values[-1].value).endswith(".pt"))


def _builds_a_run_path(node: ast.AST) -> bool:
    """``x / "last.pt"``, ``Path(x, "last.pt")``, ``x.joinpath("eval")``, ``os.path.join(x, "best.pt")``."""
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
        return _names_a_run_file(node.right)
    if not isinstance(node, ast.Call):
        return False
    func = node.func
    path_call = getattr(func, "id", None) == "Path" or getattr(func, "attr", None) in ("Path", "joinpath")
    os_join = isinstance(func, ast.Attribute) and func.attr == "join" and getattr(func.value, "attr", "") == \
        "path"
    args = node.args if getattr(func, "attr", None) == "joinpath" else node.args[1:]
    return (path_call or os_join) and any(_names_a_run_file(a) for a in args)


def run_paths_outside_runs(root: Path) -> list[str]:
    """Rule 5: a run-folder path spelled in ``launch/`` outside ``launch/runs.py``."""
    bad = []
    for mod, path in modules(root).items():
        if not mod.startswith("launch") or mod == "launch.runs":
            continue
        bad += [f"{path.relative_to(root)}:{node.lineno}" for node in ast.walk(ast.parse(path.read_text()))
                if _builds_a_run_path(node)]
    return bad


# ------------------------------------------------------------------------------------------ the tree
RULES = {"upward_imports": upward_imports, "launch_upward_imports": launch_upward_imports,
         "cycles": lambda root: cycles(import_graph(root)), "private_imports": private_imports,
         "long_files": long_files, "long_functions": long_functions, "long_docstrings": long_docstrings,
         "run_paths_outside_runs": run_paths_outside_runs}


@pytest.mark.parametrize("rule", sorted(RULES))
def test_the_tree_keeps_the_rule(rule: str) -> None:
    assert RULES[rule](ROOT) == []


def test_the_walk_finds_the_real_edges() -> None:
    """The rules above read an import graph: it is the tree's, not an empty one."""
    graph = import_graph(ROOT)
    assert sum(len(d) for d in graph.values()) > 200
    assert {"fusion.hypothesis_fusion", "parallel_backbones.branch"} <= graph["parallel_backbones.model"]
    assert "torch.distributed" in imported_names(ROOT, ROOT / "parallel_backbones" / "fanin.py")


# ------------------------------------------------------------------------------------------ a broken house
BROKEN = {
    "data/__init__.py": "",
    "data/climbs.py": "def g():\n    from launch.commands import train\n    return train\n",
    "data/ring_a.py": "from data import ring_b\n",
    "data/ring_b.py": "from . import ring_a\n",
    "data/peeks.py": "from data.ring_a import _helper\n",
    "data/long.py": "def f():\n" + "    x = 1\n" * 60 + "    return x\n",
    "fusion/__init__.py": '"""' + "an essay\n" * 25 + '"""\n',
    "parallel_backbones/__init__.py": "",
    "parallel_backbones/model.py": "import importlib\nD = importlib.import_module('torch.distributed')\n",
    "launch/__init__.py": "",
    "launch/runs.py": "def last(run):\n    return run / 'last.pt'\n",
    "launch/commands/__init__.py": "",
    "launch/commands/train.py": "from launch.training import fit\n",
    "launch/training/__init__.py": "",
    "launch/training/fit.py": "from launch.commands.train import run\n",
    "launch/training/paths.py": (
        "import os\nfrom pathlib import Path\n\n"
        "def paths(run, which):\n"
        "    return [run / 'last.pt', Path(run, 'eval'), run.joinpath('best.pt'),\n"
        "            os.path.join(run, 'config.toml'), run / f'{which}.pt', Path(run, 'notes.txt')]\n"),
    "launch/stray.py": "",
}


def test_each_rule_flags_a_broken_house(tmp_path: Path) -> None:
    """Every rule fails on a small package that breaks it, and names what broke it."""
    for name, text in BROKEN.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(tmp_path)
    assert graph["data.ring_a"] == {"data.ring_b"} and graph["data.ring_b"] == {"data.ring_a"}
    assert graph["launch.commands.train"] == {"launch.training.fit"}
    assert upward_imports(tmp_path) == ["data.climbs imports launch.commands",
                                        "data.climbs imports launch.commands.train",
                                        "parallel_backbones.model imports torch.distributed"]
    assert launch_upward_imports(tmp_path) == [
        "launch.stray has no rank of its own",
        "launch.training.fit (training) imports launch.commands.train (commands)"]
    assert sorted(cycles(graph)) == [["data.ring_a", "data.ring_b"],
                                     ["launch.commands.train", "launch.training.fit"]]
    assert private_imports(tmp_path) == ["data.peeks imports data.ring_a._helper"]
    assert long_functions(tmp_path) == ["data/long.py:1 f: 62 lines"]
    assert long_docstrings(tmp_path) == ["fusion/__init__.py: a 26-line module docstring"]
    assert sorted(run_paths_outside_runs(tmp_path)) == ["launch/training/paths.py:5"] * 3 + \
        ["launch/training/paths.py:6"] * 2
    (tmp_path / "data/long.py").write_text("\n" * MAX_FILE_LINES + "x = 1\n")
    assert long_files(tmp_path) == [f"data/long.py: {MAX_FILE_LINES + 1} lines"]


def test_the_launch_ranks_order_the_concerns() -> None:
    assert rank("launch.training.fit") > rank("launch.commands.train")
    assert rank("launch.runs") > rank("launch.config") > rank("launch.training.fit")
    assert rank("data.world") is None
