"""The layout's rules, checked on the source (docs/architecture.md):

- imports point down the layer table `LAYERS` (a module may import its own layer and the ones
  below it, never one above);
- no import circle between modules;
- no file over `MAX_FILE_LINES` lines and no function over `MAX_FUNCTION_LINES` lines.

Imports are read with `ast`, at module level and inside functions alike: a lazy import inside a
function is still an arrow of the graph (it only moves the cost of loading to the first call).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "cari4d"

# Top to bottom. A module belongs to the first entry whose prefix names it or a package above it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("applications", ("cari4d.apps", "cari4d.cli")),
    ("run", ("cari4d.run",)),
    ("method", ("cari4d.human", "cari4d.object", "cari4d.joint", "cari4d.coconet")),
    ("results", ("cari4d.eval", "cari4d.viz", "cari4d.synth")),
    ("data", ("cari4d.perception", "cari4d.body", "cari4d.io")),
    ("geometry", ("cari4d.geometry",)),
    ("core", ("cari4d.core", "cari4d")),
)
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80

# Offenders still to split, each with its size when it was listed: none today. An entry needs a
# reason beside it, and goes when its file or function is split (the test says when).
ALLOWED_LONG_FILES: dict[str, int] = {}
ALLOWED_LONG_FUNCTIONS: dict[str, int] = {}


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _imported(node: ast.AST, module: str, is_package: bool, modules: dict[str, Path]) -> set[str]:
    if isinstance(node, ast.Import):
        return {a.name for a in node.names}
    if not isinstance(node, ast.ImportFrom):
        return set()
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - node.level + 1]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    # `from cari4d.run import cache` imports the module cari4d.run.cache, not only the package
    return {f"{name}.{a.name}" if f"{name}.{a.name}" in modules else name for a in node.names}


def import_graph() -> dict[str, set[str]]:
    """Module -> the cari4d modules it imports anywhere in its file."""
    modules = module_files()
    graph = {}
    for module, path in modules.items():
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            found |= _imported(node, module, path.name == "__init__.py", modules)
        graph[module] = {m for m in found if m.split(".")[0] == "cari4d" and m != module}
    return graph


def layer_of(module: str) -> int:
    for rank, (_, prefixes) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return rank
    raise AssertionError(f"{module} is in no layer of LAYERS: add its package to the table")


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_module_has_a_layer():
    for module in module_files():
        layer_of(module)


def test_imports_point_down():
    graph = import_graph()
    upward = sorted(f"{m} ({LAYERS[layer_of(m)][0]}) -> {t} ({LAYERS[layer_of(t)][0]})"
                    for m, targets in graph.items() for t in targets if layer_of(t) < layer_of(m))
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_import_circle():
    found = circles(import_graph())
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_graph_sees_lazy_and_relative_imports():
    graph = import_graph()
    assert "cari4d.run.stages" in graph["cari4d.run.runner"]  # imported inside a function
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _long_files() -> dict[str, int]:
    out = {}
    for path in module_files().values():
        lines = path.read_text().count("\n")
        if lines > MAX_FILE_LINES:
            out[str(path.relative_to(SRC))] = lines
    return out


def _long_functions() -> dict[str, int]:
    out = {}
    for path in module_files().values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    out[f"{path.relative_to(SRC)}:{node.name}"] = lines
    return out


@pytest.mark.parametrize("found, allowed, limit", [
    pytest.param(_long_files, ALLOWED_LONG_FILES, MAX_FILE_LINES, id="files"),
    pytest.param(_long_functions, ALLOWED_LONG_FUNCTIONS, MAX_FUNCTION_LINES, id="functions"),
])
def test_sizes(found, allowed, limit):
    offenders = found()
    new = {k: v for k, v in offenders.items() if k not in allowed}
    assert not new, f"over {limit} lines:\n" + "\n".join(f"{k}: {v}" for k, v in sorted(new.items()))
    # an allow-list entry that no longer offends must go, so that the list only shrinks
    stale = sorted(set(allowed) - set(offenders))
    assert not stale, f"no longer over {limit} lines, remove from the allow-list: {stale}"


# ---------------------------------------------------------------------------------------- docs
DOCS = sorted((SRC.parent / "docs").glob("*.md")) + [SRC.parent / "README.md"]
_DOTTED = re.compile(r"(?<![\w./])cari4d(?:\.[A-Za-z_]\w*)+")
_PATH = re.compile(r"(?<![\w/.])(?:src/)?(cari4d/[\w/]+\.py)\b")
_SHORT_PATH = re.compile(r"(?<![\w/.])((?:" + "|".join(
    ("apps", "run", "human", "object", "joint", "coconet", "eval", "viz", "synth", "perception", "body", "io",
     "geometry", "core")) + r")/\w+\.py)\b")


def _top_level_names(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def _missing_reference(ref: str, modules: dict[str, Path]) -> bool:
    """Whether dotted ``ref`` names no module and no top-level name of the longest module it starts with."""
    parts = ref.split(".")
    k = max(i for i in range(1, len(parts) + 1) if ".".join(parts[:i]) in modules)
    return k < len(parts) and parts[k] not in _top_level_names(modules[".".join(parts[:k])])


def test_docs_name_modules_that_exist():
    modules = module_files()
    bad = []
    for doc in DOCS:
        for lineno, line in enumerate(doc.read_text().splitlines(), 1):
            refs = [r for r in _DOTTED.findall(line) if _missing_reference(r, modules)]
            paths = [p for p in _PATH.findall(line) if not (SRC / p).is_file()]
            paths += [p for p in _SHORT_PATH.findall(line) if not (PACKAGE / p).is_file()]
            bad += [f"{doc.name}:{lineno}: {r}" for r in refs + paths]
    assert not bad, "docs name code that is not there:\n" + "\n".join(bad)
