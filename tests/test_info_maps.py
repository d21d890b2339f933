"""``gptdriver info`` counts the frames with a map and the map's bad-geometry skips."""

from __future__ import annotations

import json

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.frames.roadmap import RoadMap
from gptdriver.testing import make_frame
from gptdriver.testing.factory import straight_road_map


def test_info_counts_maps_skips_and_dead_ends(capsys, tmp_path):
    skipped = RoadMap(lanes=straight_road_map().lanes, route=("lane-1",), skipped_lanes=3, route_dead_end=True)
    frames = [
        make_frame(token="a", scene_id="s0", road_map=straight_road_map()),
        make_frame(token="b", scene_id="s1", road_map=skipped),
        make_frame(token="c", scene_id="s2"),
    ]
    path = write_dataset(tmp_path / "ds", frames, source="test")
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["frames_with_map"], info["map_skipped_lanes"], info["map_route_dead_ends"]) == (2, 3, 1)
    assert main(["info", str(path)]) == 0
    assert "map: 2 of 3 frames have one; 3 lanes skipped for bad geometry, 1 routes end" in " ".join(
        capsys.readouterr().out.split()
    )


def test_info_says_why_a_source_has_no_map(capsys, tmp_path):
    from gptdriver.sources.synthetic_kinematics import KinematicsConfig, write_kinematics_dataset

    path = write_kinematics_dataset(KinematicsConfig(frames=20, seed=0), tmp_path / "kin")
    assert main(["info", str(path)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "map: 0 of 20 frames have one" in out and "kinematics frames are drawn motion states with no road" in out
