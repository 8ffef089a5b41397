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
    for name in ("filter.py", "projection.py"):
        assert "gymnasium" not in _imports(ROOT / "safety_filter" / name), name
