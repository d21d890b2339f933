"""``gptdriver simulate`` and ``gptdriver info`` through ``gptdriver.cli.main``."""

from __future__ import annotations

import json

import pytest

from gptdriver.cli import main


def _fails(capsys, argv, *fragments):
    code = main(argv)
    err = capsys.readouterr().err
    assert code != 0, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, err
    return err


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["--env", "motorway"], ["unknown environment 'motorway'", "highway, merge, roundabout, intersection"]),
        (["--scenes", "0"], ["--scenes must be positive, got 0"]),
        (["--scenes", "-3"], ["--scenes must be positive, got -3"]),
        (["--vehicles", "0"], ["--vehicles must be positive"]),
        (["--duration", "-1"], ["--duration must be at least 5 s"]),
        (["--workers", "0"], ["--workers must be positive"]),
        (["--simulation-frequency", "15"], ["multiple of 2 Hz", "got 15"]),
        (["--prediction", "oracle"], ["unknown prediction model 'oracle'"]),
        (["--prediction", "noisy-gt", "--miss-rate", "2"], ["miss rate in [0, 1]"]),
        (["--val-fraction", "1.5"], ["--val-fraction must be in [0, 1)"]),
        (["--env", "intersection", "--lanes", "3"], ["fixed road layout"]),
        (["--env", "merge", "--density", "2"], ["no vehicle density setting"]),
    ],
)
def test_bad_arguments_are_one_line_errors(capsys, tmp_path, args, fragments):
    err = _fails(capsys, ["simulate", "--out", str(tmp_path / "ds"), *args], *fragments)
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("out", ["/proc/gptdriver-test/ds", "/dev/null/ds"])
def test_unwritable_output_is_a_clear_error(capsys, out):
    _fails(capsys, ["simulate", "--scenes", "1", "--out", out], "cannot write to")


def test_a_file_in_the_way_is_a_clear_error(capsys, tmp_path):
    (tmp_path / "ds").write_text("not a dataset")
    _fails(capsys, ["simulate", "--scenes", "1", "--overwrite", "--out", str(tmp_path / "ds")], "not a directory")


def test_simulate_then_info(capsys, tmp_path):
    out = tmp_path / "ds"
    argv = ["simulate", "--env", "highway", "--scenes", "2", "--seed", "3", "--vehicles", "12", "--duration", "6",
            "--workers", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    assert "wrote 6 frames from 2 highway scenes" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]

    _fails(capsys, argv, "already exists", "--overwrite")
    assert main([*argv, "--overwrite"]) == 0
    capsys.readouterr()

    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 6 and info["scenes"] == 2 and info["source_manifest"] == "highway-env:highway"
    assert info["splits"] == {"train": 3, "val": 3} and "ego_crashes" in info
    assert info["neighbours_within_30m"]["mean"] > 0


def test_info_on_a_missing_dataset(capsys, tmp_path):
    _fails(capsys, ["info", str(tmp_path / "nothing")], "no such dataset directory")
