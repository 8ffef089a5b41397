"""Dependencies point one way: hjr -> safety_filter -> training -> hj_envs. Read from the source
(every import statement, lazy ones inside functions included, and importlib string literals)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hj_envs", "training", "safety_filter", "hjr")
FORBIDDEN = {
    "hj_envs": {"training", "safety_filter", "hjr"},
    "training": {"safety_filter", "hjr"},
    "safety_filter": {"hjr"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", ""))
              == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
    return names


def test_the_reader_sees_lazy_and_dynamic_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from training import x\n    import importlib\n"
                 "    importlib.import_module('safety_filter.cli')\n")
    assert {"training", "safety_filter"} <= _imports(f)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_upward_import(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        up = _imports(path) & FORBIDDEN[package]
        if up:
            bad.append(f"{path.relative_to(ROOT)} imports {sorted(up)}")
    assert not bad, "\n".join(bad)


def test_the_filter_core_has_no_gymnasium_in_it():
    for path in sorted((ROOT / "safety_filter" / "filtering").glob("*.py")):
        assert "gymnasium" not in _imports(path), path.name


# ---------------------------------------------------------------- module graph: no cycles, sizes
def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_graph(root: Path, package: str) -> dict[str, set[str]]:
    """``{module: modules of the same top-level package it imports}``, lazy imports included.
    ``from a.b import c`` is an edge to ``a.b.c`` when that is a module, else to ``a.b``."""
    mods = {_module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods
                           else node.module for a in node.names]
            else:
                continue
            deps.update(t for t in targets if t in mods and t != name)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle ``[m0, m1, ..., m0]`` of ``graph``, or None (iterative depth-first search).
    A package's own ``__init__`` is skipped as a target of its submodules' imports only where it
    is the top-level package (``import a.b.c`` runs ``a/__init__`` first by Python's rules, and
    the top-level ``__init__`` re-exports the public API of every layer)."""
    top = {m for m in graph if "." not in m}
    state: dict[str, int] = {}
    for start in sorted(graph):
        if state.get(start):
            continue
        stack = [(start, iter(sorted(graph[start] - top)))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                path.pop()
                state[node] = 2
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append((nxt, iter(sorted(graph[nxt] - top))))
    return None


def test_the_cycle_finder_finds_a_planted_cycle(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "a.py").write_text("from pkg.sub.b import x\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from pkg.sub import c\n")
    (pkg / "sub" / "c.py").write_text("import pkg.sub.a\n")
    cycle = find_cycle(module_graph(tmp_path, "pkg"))
    assert cycle is not None and cycle[0] == cycle[-1]
    assert set(cycle) == {"pkg.sub.a", "pkg.sub.b", "pkg.sub.c"}
    (pkg / "sub" / "c.py").write_text("import pkg.sub\n")  # the package itself: no cycle
    assert find_cycle(module_graph(tmp_path, "pkg")) is None


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle(package):
    cycle = find_cycle(module_graph(ROOT, package))
    assert cycle is None, " -> ".join(cycle)


LAYERS = ("trust", "verification", "filtering", "integrations", "evaluation")


def test_safety_filter_layers_point_one_way():
    """trust <- verification <- filtering <- integrations <- evaluation: a layer imports only
    layers below it (lazy imports included)."""
    graph = module_graph(ROOT, "safety_filter")
    bad = []
    for mod, deps in graph.items():
        parts = mod.split(".")
        if len(parts) < 2 or parts[1] not in LAYERS:
            continue
        rank = LAYERS.index(parts[1])
        for d in deps:
            dp = d.split(".")
            if len(dp) >= 2 and dp[1] in LAYERS and LAYERS.index(dp[1]) > rank:
                bad.append(f"{mod} imports {d}")
    assert not bad, "\n".join(bad)


MAX_MODULE_LINES, MAX_CLASS_LINES = 500, 300
#: classes allowed past the limit, with the reason
SIZE_EXCEPTIONS = {
    "hj_envs/system.py:ControlAffineSystem": "the system contract: its methods are the ones a "
                                             "custom system overrides or relies on (331 lines)",
}


def test_module_and_class_sizes():
    big = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            text = path.read_text()
            if len(text.splitlines()) > MAX_MODULE_LINES:
                big.append(f"{path.relative_to(ROOT)}: {len(text.splitlines())} lines")
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.ClassDef):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_CLASS_LINES and (f"{path.relative_to(ROOT)}:{node.name}"
                                                not in SIZE_EXCEPTIONS):
                        big.append(f"{path.relative_to(ROOT)}: class {node.name} {n} lines")
    assert not big, "\n".join(big)
