"""The benchmark scripts run outside the test suite, so their imports of the package (many inside
functions) are checked here: a rename in the package must not leave a benchmark broken."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


def package_imports(path: Path) -> list[tuple[str, str]]:
    """(module, name) of every ``from gptdriver... import name`` in the file, at any depth."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return [
        (node.module, alias.name)
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "gptdriver"
        for alias in node.names
    ]


def resolves(module: str, name: str) -> bool:
    imported = importlib.import_module(module)
    if hasattr(imported, name):
        return True
    try:
        importlib.import_module(f"{module}.{name}")
    except ImportError:
        return False
    return True


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda path: path.name)
def test_every_package_import_of_a_benchmark_resolves(path):
    broken = [f"from {module} import {name}" for module, name in package_imports(path) if not resolves(module, name)]
    assert not broken, f"{path.name}: {broken}"


def test_the_check_finds_a_stale_import(tmp_path):
    stale = tmp_path / "bench_stale.py"
    stale.write_text("def main():\n    from gptdriver.planners.lm.run import load_language_planner\n")
    assert package_imports(stale) == [("gptdriver.planners.lm.run", "load_language_planner")]
    assert not resolves("gptdriver.planners.lm.run", "load_language_planner")
    assert resolves("gptdriver.planners.spec", "load_language_planner")
