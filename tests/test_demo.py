"""The main job end to end, on a tiny preset: every stage runs, writes its outputs and resumes."""

import dataclasses
import json
from pathlib import Path

import pytest

from gptdriver import demo as demo_module
from gptdriver.cli import main
from gptdriver.dataset import load_dataset
from gptdriver.dataset.predictions import read_predictions
from gptdriver.demo import DemoConfig, preset_named, run_demo
from gptdriver.errors import GptDriverError

TINY = DemoConfig(
    name="tiny",
    scenes={"highway": 2, "merge": 2, "roundabout": 2, "intersection": 3},
    duration=8.0,
    train_minutes=0.3,
    train_epochs=1.0,
    max_val_frames=8,
    figures=2,
    evaluations=1,
)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # simulates, trains and plans twice: minutes on 2 busy cores
def test_demo_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "demo"
    result = run_demo(out, TINY, from_scratch=True)
    for name in ("report.md", "metrics.json", "demo.json", "l2.png", "collision.png", "language/examples.txt"):
        assert (out / name).exists(), name
    assert len(list((out / "figures").glob("*.png"))) >= 1
    planners = set(result.metrics)
    assert planners == {
        "gpt-driver",
        "constant-velocity",
        "constant-acceleration",
        "lane-velocity",
        "ego-mlp",
        "object-mlp",
        "context-mlp",
        "memory",
    }
    frames = {m["frames"] for m in result.metrics.values()}
    assert len(frames) == 1  # every planner is scored on the same frames
    lm = result.metrics["gpt-driver"]
    # Every val frame was planned and scored, and the frames the model failed on count as invalid.
    planned = read_predictions(out / "predictions" / "gpt-driver.jsonl")
    val_frames = load_dataset(out / "data" / "mixed").split("val")
    assert len(planned) == lm["frames"] == min(TINY.max_val_frames, len(val_frames))
    assert lm["invalid"] == sum(not plan.valid for plan in planned.values())
    report = (out / "report.md").read_text()
    assert "gpt-driver" in report and "ego-mlp" in report
    assert f"median of {TINY.samples} sampled trajectories" in report  # how the LM decoded is on the report
    # The examples to read are written with the prompts the model was trained on.
    from gptdriver.language.prompts import PromptEncoder
    from gptdriver.planners.lm.run import read_run_config

    trained = read_run_config(out / "model")
    system = PromptEncoder(trained.prompt_config(out / "model")).system_message(reasoning=True)
    assert system in (out / "language" / "examples.txt").read_text()
    # Its schedule is fitted to the time limit, so training ends annealed, never cut off mid-way.
    training = json.loads((out / "demo.json").read_text())["training"]
    assert trained.training["fit_to_time"] and trained.status == "done"
    assert trained.training["evaluations"] == TINY.evaluations
    assert training["steps"] == training["schedule_steps"] and not training["stopped_by_time_limit"]

    # A rerun reuses the data and predictions: the frames already planned are not planned again.
    predictions = (out / "predictions" / "gpt-driver.jsonl").read_text()
    again = run_demo(out, TINY, from_scratch=True)
    assert (out / "predictions" / "gpt-driver.jsonl").read_text() == predictions
    assert again.metrics["gpt-driver"]["l2"] == lm["l2"]
    assert json.loads((out / "demo.json").read_text())["preset"]["name"] == "tiny"


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(GptDriverError, match="unknown preset 'huge'"):
        preset_named("huge")


def test_demo_command_runs_the_preset_it_names_with_its_seed(monkeypatch, tmp_path):
    ran = []
    monkeypatch.setattr(demo_module, "run_demo", lambda out, preset, **kwargs: ran.append((Path(out), preset)))
    assert main(["demo", "--quick", "--seed", "3", "--out", str(tmp_path / "q")]) == 0
    assert main(["demo", "--out", str(tmp_path / "d")]) == 0
    (quick_out, quick), (default_out, default) = ran
    assert (quick_out, quick.name, quick.seed) == (tmp_path / "q", "quick", 3)
    assert (default_out, default.name, default.seed) == (tmp_path / "d", "default", 0)
    # An override replaces that field alone, and leaves the preset it came from as it was.
    assert quick == dataclasses.replace(preset_named("quick"), seed=3)
    assert preset_named("quick").seed == 0
    assert preset_named("quick", samples=None).samples == preset_named("quick").samples  # None: not given
