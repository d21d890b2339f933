"""The CLI's error contract: usage errors exit 2, user errors exit 1, neither prints a traceback."""

import subprocess
import sys

import pytest

from gptdriver.cli import main


@pytest.mark.parametrize(
    "argv",
    [["nosuch-command"], ["evaluate"], ["info", "--no-such-option", "x"]],
)
def test_usage_errors_exit_2_without_traceback(argv, capsys):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    assert "Error" in captured.err


def test_user_error_is_one_line_exit_1(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "missing" in err and "\n" not in err


def test_markup_in_messages_is_printed_literally(tmp_path, capsys):
    # A message with brackets (e.g. an install hint naming an extra) must survive rich's markup.
    assert main(["info", str(tmp_path / "gptdriver[nuscenes]")]) == 1
    assert "gptdriver[nuscenes]" in capsys.readouterr().err


def test_help_exits_0():
    result = subprocess.run([sys.executable, "-m", "gptdriver", "--help"], capture_output=True, text=True)
    assert result.returncode == 0
    assert "simulate" in result.stdout and "evaluate" in result.stdout
