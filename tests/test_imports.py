"""The import graph of edge_runtime/, exporter/ and benchmarks/ (read with ast,
nothing imported): no module imports itself round a cycle, counting imports
inside functions too (a lazy import hides a cycle, it does not remove it), and
the edge runtime never imports the exporter or torch (it runs on a robot with
numpy and onnxruntime only)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("edge_runtime", "exporter", "benchmarks")


def module_files(root: Path = REPO, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under the packages."""
    out: dict[str, Path] = {}
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


def imported_names(name: str, path: Path) -> list[str]:
    """Every module a file imports (absolute dotted names, anywhere in the file:
    top level, functions, try blocks). For ``from X import Y`` both X.Y (when
    Y is a submodule) and X are candidates; resolve() picks."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    out: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            out += [f"{base}.{a.name}" if a.name != "*" else base for a in node.names]
    return out


def resolve(dotted: str, modules: dict[str, Path]) -> str | None:
    """The longest known module that `dotted` names (X.Y -> X when Y is an
    attribute, not a submodule); None for third-party and stdlib modules."""
    while dotted and dotted not in modules:
        dotted = dotted.rpartition(".")[0]
    return dotted or None


def import_graph(root: Path = REPO, packages=PACKAGES) -> dict[str, set[str]]:
    """module -> the modules of these packages it imports. Importing a.b.c
    also runs a/__init__ and a/b/__init__; those implicit parent edges are not
    drawn (a package's __init__ importing its own submodules is no cycle), but
    ``from a.b import name`` of an attribute is an edge to a.b."""
    modules = module_files(root, packages)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = {resolve(d, modules) for d in imported_names(name, path)}
        graph[name] = {d for d in deps if d and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan,
    iterative), each sorted, the list sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return sorted(found)


def in_area(comp: list[str], area: str) -> bool:
    """A cycle belongs to the innermost listed area holding one of its modules."""
    def area_of(m: str) -> str:
        return max((a for a in AREAS if m == a or m.startswith(a + ".")), key=len)
    return any(area_of(m) == area for m in comp)


# exporter/baselines is its own area (its __init__ and the link modules once
# imported each other; they now share exporter/baselines/common.py), and so is
# the evaluator exporter/eval (one module per concern, split out of one file).
AREAS = ("edge_runtime", "exporter", "exporter.baselines", "exporter.eval", "benchmarks")


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


@pytest.mark.parametrize("area", [
    "edge_runtime",
    "exporter",
    "exporter.baselines",
    "exporter.eval",
    "benchmarks",
])
def test_no_import_cycles(graph, area):
    bad = [c for c in cycles(graph) if in_area(c, area)]
    assert not bad, "import cycles (imports inside functions count): " + "; ".join(" <-> ".join(c) for c in bad)


def test_edge_runtime_imports_neither_exporter_nor_torch():
    modules = module_files()
    bad = []
    for name, path in modules.items():
        if name.split(".")[0] != "edge_runtime":
            continue
        for dotted in imported_names(name, path):
            top = dotted.split(".")[0]
            if top in ("exporter", "torch", "torchaudio"):
                bad.append(f"{path.relative_to(REPO)}: {dotted}")
    assert not bad, "the edge runtime must not import the exporter or torch: " + ", ".join(bad)


def test_the_checker_finds_cycles(tmp_path):
    """The checker itself: a cycle through a function-level relative import
    and a `from pkg import attribute` edge are found; a package __init__
    importing its own submodule is not a cycle."""
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("import os\nfrom .b import f\n")
    (pkg / "b.py").write_text("def f():\n    from .a import g\n")
    (pkg / "sub" / "__init__.py").write_text("def lazy():\n    from . import c\n")
    (pkg / "sub" / "c.py").write_text("from p.sub import lazy\n")
    (pkg / "d.py").write_text("from p import sub\n")
    g = import_graph(tmp_path, ("p",))
    assert g["p"] == {"p.a"} and g["p.d"] == {"p.sub"}
    assert cycles(g) == [["p.a", "p.b"], ["p.sub", "p.sub.c"]]
