"""The package's shape (ARCHITECTURE.md): no import circle between its modules, at most eight plain
modules at the root of ``pcnormal/``, and a one-sentence first line in every package's docstring.

The import graph is read from the source with ``ast`` (nothing is imported): every ``import`` and
``from ... import`` of ``pcnormal`` in a module, absolute or relative at any level, at the top or
inside a function (a lazy import still ties the two modules together). ``from P import x`` depends
on the module ``P.x`` where that is a module, else on ``P`` itself (for a package, its
``__init__``); ``import P.m`` depends on ``P.m``.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "pcnormal"
MAX_ROOT_MODULES = 8


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package's ``__init__``), for every module under pcnormal/."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the pcnormal modules it imports (itself excluded)."""
    mods = _modules()
    graph = {}
    for name, (path, is_pkg) in mods.items():
        package = name if is_pkg else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.split(".")[0] == "pcnormal"}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[:len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] != "pcnormal":
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in mods else target)
        unknown = sorted(d for d in deps if d not in mods)
        assert not unknown, f"{name} imports {unknown}, which do not exist"
        graph[name] = deps - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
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
    return found


def test_no_import_circle():
    graph = import_graph()
    found = cycles(graph)
    lines = [" <-> ".join(c) + ": " + "; ".join(
        f"{m} -> {', '.join(sorted(d for d in graph[m] if d in c))}" for m in c) for c in found]
    assert not found, "import circles:\n" + "\n".join(lines)


def test_cycle_finder_finds_a_circle():
    """The check above can fail: a lazy two-module circle and a longer one are found."""
    graph = {"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c", "a"}, "f": set()}
    assert sorted(cycles(graph)) == [["a", "b"], ["c", "d", "e"]]


def test_graph_sees_lazy_and_relative_imports():
    graph = import_graph()
    # a function-level relative import two levels up (cli/info.py: ``from ..shipped import``)
    assert "pcnormal.shipped" in graph["pcnormal.cli.info"]
    # ``from . import options`` is the module, not the package
    assert "pcnormal.cli.options" in graph["pcnormal.cli.estimate"]
    assert "pcnormal.cli" not in graph["pcnormal.cli.estimate"]


def test_at_most_eight_plain_modules_at_the_root():
    """Counted: every ``pcnormal/*.py`` but ``__init__.py`` and ``__main__.py``."""
    plain = sorted(p.name for p in PACKAGE.glob("*.py")
                   if p.name not in ("__init__.py", "__main__.py"))
    assert len(plain) <= MAX_ROOT_MODULES, plain


def test_every_package_says_in_one_line_what_it_holds():
    packages = [PACKAGE] + sorted(p for p in PACKAGE.rglob("*")
                                  if p.is_dir() and (p / "__init__.py").is_file())
    assert len(packages) > 5
    for pkg in packages:
        init = pkg / "__init__.py"
        doc = ast.get_docstring(ast.parse(init.read_text()), clean=False)
        assert doc, f"{init}: no docstring"
        lines = doc.splitlines()
        first = lines[0].strip()
        assert first.endswith(".") and len(first) > 20, f"{init}: first line {first!r}"
        assert len(lines) == 1 or not lines[1].strip(), \
            f"{init}: the first line is not a sentence of its own (line 2 continues it)"


def test_every_folder_under_the_package_is_a_package():
    """A folder of modules without ``__init__.py`` would be a namespace package nobody documents
    (``__pycache__`` and folders without Python aside)."""
    for folder in PACKAGE.rglob("*"):
        if folder.is_dir() and folder.name != "__pycache__" and any(folder.glob("*.py")):
            assert (folder / "__init__.py").is_file(), folder


def test_no_circle_between_packages():
    """One level up too: the packages and root modules (``runtime``, ``io``, ``estimators``, ...)
    import each other one way only, in the order of ARCHITECTURE.md's table."""
    def unit(name: str) -> str:
        return name.split(".")[1] if "." in name else name
    graph: dict[str, set[str]] = {}
    for mod, deps in import_graph().items():
        graph.setdefault(unit(mod), set()).update(unit(d) for d in deps if unit(d) != unit(mod))
    for deps in list(graph.values()):
        for d in deps:
            graph.setdefault(d, set())
    assert not cycles(graph), cycles(graph)
