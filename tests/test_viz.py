"""Reasoning figures (Fig. 4): notable-object matching, the PNGs, picking telling frames, and ``gptdriver viz``."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from gptdriver.cli import main
from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.dataset.predictions import write_predictions
from gptdriver.experiments.figures import interesting_frames
from gptdriver.frames.plan import Plan
from gptdriver.reports.reasoning_figure import draw_reasoning_figure, notable_object_indices
from gptdriver.testing import make_frame

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# A highlighted box: tab:red at alpha 0.8 over the white background.
HIGHLIGHT = 0.8 * np.array([0.839, 0.153, 0.157]) + 0.2


def crowded_frame():
    return make_frame(
        token="crowded",
        scene_id="s0",
        speed=6.0,
        objects=[
            {"category": "vehicle.car", "xy": (0.5, 12.0)},
            {"category": "vehicle.truck", "xy": (0.9, 12.2), "size": (8.0, 2.5)},
            {"category": "vehicle.car", "xy": (-3.5, 20.0)},
        ],
    )


def test_notable_matching_names_the_object_of_the_mentioned_kind_and_place():
    frame = crowded_frame()
    # The car sits exactly at the point, but the line names a truck: the truck 0.45 m away is meant.
    assert notable_object_indices(frame, ["truck at (0.50,12.00)"]) == [1]
    assert notable_object_indices(frame, ["car at (-3.50,20.00)"]) == [2]
    assert notable_object_indices(frame, ["car at (0.50,12.00), car at (-3.50,20.00)"]) == [0, 2]
    assert notable_object_indices(frame, ["car at (0.5,12.0)", "car at (0.50,12.00)"]) == [0]  # once each
    assert notable_object_indices(frame, ["bus at (0.50,12.00)"]) == [0]  # no bus here: by position alone
    assert notable_object_indices(frame, ["car at (5.00,5.00)", "None", "car ahead"]) == []
    assert notable_object_indices(make_frame(token="empty"), ["car at (0.50,12.00)"]) == []


def red_pixels(path) -> int:
    image = imread(path)[..., :3]
    return int((np.abs(image - HIGHLIGHT).max(axis=2) < 0.06).sum())


def test_figure_is_a_png_and_highlights_only_named_objects(tmp_path):
    frame = crowded_frame()
    text = "Thoughts:\n - Notable Objects from Perception: truck at (0.90,12.20)\nMeta Action: STOP\nTrajectory:\n[...]"
    named = Plan(frame.token, frame.truth.future * 0.5, text=text, notable_objects=["truck at (0.90,12.20)"])
    plain = Plan(frame.token, frame.truth.future * 0.5, text="Trajectory:\n[...]")
    with_notable = draw_reasoning_figure(frame, named, tmp_path / "named.png", note="picked for a test")
    without = draw_reasoning_figure(frame, plain, tmp_path / "sub" / "plain.png")
    for path in (with_notable, without):
        assert path.read_bytes().startswith(PNG_SIGNATURE) and path.stat().st_size > 20_000
    assert red_pixels(with_notable) > 200 and red_pixels(without) == 0
    invalid = draw_reasoning_figure(
        frame, Plan(frame.token, None, failure="no_list", text="gibberish"), tmp_path / "bad.png"
    )
    assert invalid.read_bytes().startswith(PNG_SIGNATURE)


def scene_frames():
    turn = np.column_stack([-0.4 * np.arange(1, 7) ** 2 / 2, 3.0 * np.arange(1, 7)])  # ends 7.2 m left
    return [
        crowded_frame(),
        make_frame(token="turning", scene_id="s1", speed=6.0, future=turn),
        make_frame(token="failed", scene_id="s2", speed=8.0),
        make_frame(token="crash", scene_id="s3", speed=5.0, objects=[{"xy": (3.5, 15.0)}]),
        make_frame(token="boring", scene_id="s4", speed=4.0),
    ]


def scene_plans(frames):
    by_token = {f.token: f for f in frames}
    into_neighbour = np.column_stack([np.linspace(0.6, 3.5, 6), 5.0 * 0.5 * np.arange(1, 7)])
    return {
        "crowded": Plan("crowded", by_token["crowded"].truth.future, notable_objects=["car at (0.50,12.00)"]),
        "turning": Plan("turning", by_token["turning"].truth.future + 0.1),
        "failed": Plan("failed", None, failure="no_list", text="no trajectory here"),
        "crash": Plan("crash", into_neighbour),
        "boring": Plan("boring", by_token["boring"].truth.future + 0.2),
    }


def test_interesting_frames_take_each_kind_in_turn():
    frames = scene_frames()
    picks = interesting_frames(frames, scene_plans(frames), 4)
    assert [(p.reason, p.frame.token) for p in picks] == [
        ("notable objects", "crowded"),
        ("turn", "turning"),
        ("invalid output", "failed"),
        ("collision", "crash"),
    ]
    everything = interesting_frames(frames, scene_plans(frames), 10)
    assert len(everything) == 5 and everything[-1].reason == "largest error"
    assert interesting_frames(frames, {}, 3) == []


@pytest.fixture
def files(tmp_path):
    frames = scene_frames()
    data = write_dataset(
        tmp_path / "data", frames, source="test", splits={"train": ["s4"], "val": ["s0", "s1", "s2", "s3"]}
    )
    pred = tmp_path / "pred.jsonl"
    write_predictions(pred, [plan for token, plan in scene_plans(frames).items() if token != "boring"])
    return data, pred


def test_viz_cli_draws_a_frame_by_token_or_index(tmp_path, files, capsys):
    data, pred = files
    out = tmp_path / "fig.png"
    assert main(["viz", "--data", str(data), "--pred", str(pred), "--token", "crowded", "--out", str(out)]) == 0
    assert out.read_bytes().startswith(PNG_SIGNATURE) and red_pixels(out) > 200
    assert (
        main(
            [
                "viz",
                "--data",
                str(data),
                "--pred",
                str(pred),
                "--index",
                "1",
                "--split",
                "val",
                "--out",
                str(tmp_path / "d"),
            ]
        )
        == 0
    )
    assert (tmp_path / "d" / "turning.png").exists()
    assert "wrote" in capsys.readouterr().out


def test_viz_cli_auto_writes_the_telling_frames_into_a_directory(tmp_path, files, capsys):
    data, pred = files
    out = tmp_path / "figures"
    assert main(["viz", "--data", str(data), "--pred", str(pred), "--auto", "3", "--out", str(out)]) == 0
    names = sorted(path.name for path in out.iterdir())
    assert names == ["01-notable_objects-crowded.png", "02-turn-turning.png", "03-invalid_output-failed.png"]
    assert "invalid output: failed" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--token", "nope", "--out", "x.png"], "no frame with token 'nope'"),
        (
            ["--token", "boring", "--out", "x.png"],
            "hold no plan for frame 'boring' (4 plans, e.g. crash, crowded, failed)",
        ),
        (["--index", "9", "--out", "x.png"], "index 9 out of range"),
        (["--out", "x.png"], "exactly one of --token, --index or --auto"),
        (["--token", "crowded", "--auto", "2", "--out", "x"], "exactly one of --token, --index or --auto"),
        (["--auto", "2", "--out", "x.png"], "--out must be a directory"),
        (["--auto", "0", "--out", "x"], "at least 1 figure"),
        (["--auto", "2", "--split", "train", "--out", "x"], "none of the 4 plans"),
    ],
)
def test_viz_cli_errors_are_one_line(tmp_path, files, capsys, extra, message):
    data, pred = files
    assert (
        main(
            [
                "viz",
                "--data",
                str(data),
                "--pred",
                str(pred),
                *[str(tmp_path / a) if a.startswith("x") else a for a in extra],
            ]
        )
        == 1
    )
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_viz_cli_missing_predictions_file(tmp_path, files, capsys):
    data, _ = files
    assert (
        main(
            [
                "viz",
                "--data",
                str(data),
                "--pred",
                str(tmp_path / "none.jsonl"),
                "--index",
                "0",
                "--out",
                str(tmp_path / "f.png"),
            ]
        )
        == 1
    )
    assert "none.jsonl" in capsys.readouterr().err
    assert load_dataset(data).frames  # the dataset itself is fine


def test_figure_draws_the_map_s_lanes_and_highlights_the_route(tmp_path):
    from matplotlib.colors import to_rgb

    from gptdriver.reports.reasoning_figure import ROUTE_COLOUR
    from gptdriver.testing.factory import straight_road_map

    # tab:cyan at alpha 0.35 over white: the route band.
    band = 0.35 * np.array(to_rgb(ROUTE_COLOUR)) + 0.65

    def band_pixels(path) -> int:
        return int((np.abs(imread(path)[..., :3] - band).max(axis=2) < 0.04).sum())

    mapped = make_frame(token="mapped", speed=6.0, road_map=straight_road_map())
    bare = make_frame(token="bare", speed=6.0)
    with_map = draw_reasoning_figure(mapped, None, tmp_path / "mapped.png")
    without_map = draw_reasoning_figure(bare, None, tmp_path / "bare.png")
    assert band_pixels(with_map) > 1000 and band_pixels(without_map) == 0
    # The lane edges add dark grey lines to the picture.
    grey = lambda path: int((np.abs(imread(path)[..., :3] - np.array(to_rgb("darkgray"))).max(axis=2) < 0.03).sum())  # noqa: E731
    assert grey(with_map) > grey(without_map) + 500
