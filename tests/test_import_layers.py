"""The layers of the data flow hold: import-linter's contracts in pyproject.toml (issue 23).

``make lint`` runs the same check (``lint-imports``); these tests run it with the suite, and show that
a back import or an import loop breaks it.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter")

ROOT = Path(__file__).resolve().parents[1]


def lint_imports(package_parent: Path) -> subprocess.CompletedProcess:
    """Run ``lint-imports`` with the repository's contracts on the ``gptdriver`` under ``package_parent``."""
    script = Path(sys.executable).with_name("lint-imports")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "importlinter.cli"]
    environment = {**os.environ, "PYTHONPATH": str(package_parent)}
    return subprocess.run(
        [*command, str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=package_parent,
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_package_keeps_its_layers():
    result = lint_imports(ROOT / "src")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "3 kept, 0 broken" in result.stdout


def test_a_back_import_and_a_loop_break_the_contracts(tmp_path):
    shutil.copytree(ROOT / "src" / "gptdriver", tmp_path / "gptdriver", ignore=shutil.ignore_patterns("checkpoints"))
    # The data model reaching up into the planners, and the planner and its run directory importing each other.
    with open(tmp_path / "gptdriver" / "frames" / "plan.py", "a") as plan:
        plan.write("\nfrom gptdriver.planners.base import Planner\n")
    with open(tmp_path / "gptdriver" / "planners" / "lm" / "planner.py", "a") as planner:
        planner.write("\nfrom gptdriver.planners.lm.run import read_run_config\n")
    with open(tmp_path / "gptdriver" / "planners" / "lm" / "run.py", "a") as run:
        run.write("\nfrom gptdriver.planners.lm.planner import LanguageModelPlanner\n")
    result = lint_imports(tmp_path)
    assert result.returncode != 0
    assert "gptdriver.frames is not allowed to import gptdriver.planners" in result.stdout
    assert "No cycles are allowed in gptdriver.planners.lm" in result.stdout
