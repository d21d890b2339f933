"""The map through the command line: ``prompt --map``, ``tokens --map`` and ``baseline lane-velocity``."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import predictions, write_dataset
from gptdriver.testing import make_frame
from gptdriver.testing.factory import straight_road_map


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """8 frames in 4 scenes, the first 6 on a three-lane road, the last 2 without a map."""
    frames = [
        make_frame(
            token=f"f{i}", scene_id=f"scene-{i // 2}", speed=4.0 + i, road_map=straight_road_map() if i < 6 else None
        )
        for i in range(8)
    ]
    return write_dataset(
        tmp_path_factory.mktemp("data") / "mapped",
        frames,
        source="test",
        splits={"train": [], "val": [f"scene-{s}" for s in range(4)]},
    )


def test_prompt_with_and_without_map(capsys, mapped):
    assert main(["prompt", str(mapped), "--token", "f0", "--map"]) == 0
    out = capsys.readouterr().out
    assert "Map:\n - Route Lane-Following (next 3 seconds): [(0.00,2.00)," in out and "[-4.00, 4.00]" in out
    assert main(["prompt", str(mapped), "--token", "f0"]) == 0
    assert "Map:" not in capsys.readouterr().out


def test_tokens_counts_the_map_section(capsys, mapped):
    assert main(["tokens", str(mapped), "--token", "f0", "--map"]) == 0
    assert "│ Map " in capsys.readouterr().out
    assert main(["tokens", str(mapped), "--token", "f0"]) == 0
    assert "│ Map " not in capsys.readouterr().out


def test_lane_velocity_baseline_plans_mapped_frames_and_fails_the_others(tmp_path, capsys, mapped):
    out = tmp_path / "lane.jsonl"
    assert main(["baseline", "lane-velocity", "--data", str(mapped), "--out", str(out)]) == 0
    capsys.readouterr()
    plans = predictions.read_predictions(out)
    assert len(plans) == 8
    np.testing.assert_allclose(plans["f1"].trajectory, np.column_stack([np.zeros(6), 5.0 * 0.5 * np.arange(1, 7)]))
    assert plans["f7"].trajectory is None and plans["f7"].failure == "no map"
