"""Without the [nuscenes] extra, gptdriver import nuscenes says how to install it (main environment)."""

import importlib.util

import pytest

from gptdriver.cli import main

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("nuscenes") is not None, reason="nuscenes-devkit is installed here"
)


def test_missing_devkit_is_a_clear_error(tmp_path, capsys):
    code = main(["import", "nuscenes", "--dataroot", str(tmp_path), "--out", str(tmp_path / "ds")])
    captured = capsys.readouterr()
    assert code == 1
    assert "pip install 'gptdriver[nuscenes]'" in " ".join(captured.err.split())
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "ds").exists()


def test_the_cli_loads_without_the_devkit(capsys):
    assert main(["import", "nuscenes", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--cache-out" in out and "--maps" in out
