"""The few-shot study: same scene subsets for every method, resumable cells, Table 2 outputs, errors.

The slow tests train a tiny embedded language model for a step or two; the ICL experiment then runs
through that real local model.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from gptdriver.cli import main
from gptdriver.dataset import load_dataset, sample_scenes, write_dataset
from gptdriver.errors import GptDriverError
from gptdriver.experiments import few_shot
from gptdriver.experiments.few_shot import FewShotConfig, run_few_shot
from gptdriver.planners.lm.embedded import EmbeddedModelConfig
from gptdriver.planners.lm.training import TrainingConfig
from gptdriver.testing import make_frame

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: one torch thread on shared cores

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def frames():
    made = []
    for scene in range(10):
        for step in range(3):
            made.append(
                make_frame(
                    token=f"s{scene}-{step}",
                    scene_id=f"scene-{scene}",
                    speed=2.0 + scene + 0.5 * step,
                    acceleration=0.3 * ((scene % 3) - 1),
                    objects=[{"xy": (0.3, 8.0 + scene)}] if step == 1 else [],
                )
            )
    return made


def write_data(path):
    splits = {"train": [f"scene-{i}" for i in range(8)], "val": ["scene-8", "scene-9"]}
    return write_dataset(path, frames(), source="test", splits=splits)


@pytest.fixture
def data(tmp_path):
    return write_data(tmp_path / "data")


def baselines_only(**changes):
    settings = dict(
        fractions=(0.25, 1.0), baselines=("constant-velocity", "ego-mlp"), language_model=None, mlp_epochs=3
    )
    return FewShotConfig(**{**settings, **changes})


def counting_fits(monkeypatch):
    """Record the training frames of every baseline fit."""
    fits = []
    real = few_shot.fit_baseline

    def fit(name, frames, **options):
        fits.append((name, sorted(f.token for f in frames)))
        return real(name, frames, **options)

    monkeypatch.setattr(few_shot, "fit_baseline", fit)
    return fits


def test_baselines_train_on_the_seeded_scene_subset_and_tabulate(tmp_path, data, monkeypatch):
    fits = counting_fits(monkeypatch)
    result = run_few_shot(data, tmp_path / "out", baselines_only(seed=4))
    train_scenes = load_dataset(data).splits["train"]
    subset = set(sample_scenes(train_scenes, 0.25, seed=4))
    assert len(subset) == 2
    expected = sorted(f.token for f in frames() if f.scene_id in subset)
    assert ("ego-mlp", expected) in fits
    assert ("constant-velocity", []) in fits and len(fits) == 3  # the analytic baseline once, as reference
    cells = {(c["method"], c["fraction"]): c for c in result.cells}
    assert set(cells) == {("constant-velocity", None), ("ego-mlp", 0.25), ("ego-mlp", 1.0)}
    assert cells[("ego-mlp", 0.25)]["train_frames"] == 6 and cells[("ego-mlp", 1.0)]["train_scenes"] == 8
    summary = cells[("ego-mlp", 0.25)]["training"]
    assert summary["train_frames"] + summary["held_out_frames"] == 6

    markdown = result.markdown.read_text()
    reference = cells[("constant-velocity", None)]["metrics"]
    row = f"| constant-velocity (no training) | {reference['l2']['avg']:.2f} | {reference['l2']['avg']:.2f} |"
    assert row in markdown and "25%: 2, 100%: 8 scenes" in markdown
    mlp = cells[("ego-mlp", 0.25)]["metrics"]
    assert f"| ego-mlp | {mlp['l2']['avg']:.2f} |" in markdown
    table = json.loads(result.metrics.read_text())["table"]
    assert table["ego-mlp"]["0.25"]["l2_avg"] == mlp["l2"]["avg"]
    assert table["constant-velocity"]["1"]["collision_avg"] == reference["collision"]["avg"]
    assert result.chart.read_bytes().startswith(PNG_SIGNATURE)
    assert (tmp_path / "out" / cells[("ego-mlp", 1.0)]["predictions"]).exists()


def test_a_rerun_computes_only_the_missing_cells(tmp_path, data, monkeypatch):
    out = tmp_path / "out"
    first = run_few_shot(data, out, baselines_only())
    before = {(c["method"], c["fraction"]): c["metrics"] for c in first.cells}
    (out / "runs" / "ego-mlp" / "fraction-0.25" / "result.json").unlink()
    fits = counting_fits(monkeypatch)
    second = run_few_shot(data, out, baselines_only())
    assert [name for name, _ in fits] == ["ego-mlp"] and len(fits[0][1]) == 6
    assert (second.computed, second.reused) == (1, 2)
    # Seeded training: the redone cell has the same numbers.
    after = {(c["method"], c["fraction"]): c["metrics"] for c in second.cells}
    assert after[("ego-mlp", 0.25)]["l2"] == pytest.approx(before[("ego-mlp", 0.25)]["l2"])
    # More fractions later: only their cells are new.
    third = run_few_shot(data, out, baselines_only(fractions=(0.25, 0.5, 1.0)))
    assert third.computed == 1 and "L2 50%" in third.markdown.read_text()


def test_rerun_with_other_settings_is_refused(tmp_path, data):
    out = tmp_path / "out"
    run_few_shot(data, out, baselines_only(baselines=("constant-velocity",)))
    with pytest.raises(GptDriverError, match=r"other settings \(seed: 0 -> 1\)"):
        run_few_shot(data, out, baselines_only(baselines=("constant-velocity",), seed=1))
    with pytest.raises(GptDriverError, match="holds a 'few-shot' experiment"):
        from gptdriver.experiments.icl import ICLConfig, run_icl

        run_icl(data, out, ICLConfig(model="fake"), planner=object())


def test_few_shot_cli_runs_and_resumes(tmp_path, data, capsys):
    args = [
        "experiment",
        "few-shot",
        "--data",
        str(data),
        "--out",
        str(tmp_path / "o"),
        "--model",
        "none",
        "--baselines",
        "constant-velocity,constant-acceleration",
        "--fractions",
        "0.5,1",
    ]
    assert main(args) == 0
    assert "2 cells computed, 0 done before" in capsys.readouterr().out
    assert main(args) == 0
    assert "0 cells computed, 2 done before" in capsys.readouterr().out
    assert (tmp_path / "o" / "few_shot.md").exists() and (tmp_path / "o" / "few_shot.png").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--fractions", "0,0.5"], "0 is not in (0, 1]"),
        (["--fractions", "half"], "'half' is not a number"),
        (["--baselines", "nope"], "unknown planner 'nope'"),
        (["--max-minutes-per-run", "0"], "must be positive"),
        (["--fit-to-time"], "give it too"),
        (["--model", "gpt"], "model spec 'gpt': here it must be embedded, hf:PATH"),
        (["--model", "hf:"], "hf:PATH needs a path"),
        (["--samples", "2", "--temperature", "0"], "temperature must be positive"),
    ],
)
def test_few_shot_cli_errors_are_one_line(tmp_path, data, capsys, extra, message):
    args = ["experiment", "few-shot", "--data", str(data), "--out", str(tmp_path / "o"), "--model", "none"]
    assert main(args + extra) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_few_shot_needs_train_and_val_frames(tmp_path):
    no_train = write_dataset(
        tmp_path / "d", frames()[:6], source="test", splits={"train": [], "val": ["scene-0", "scene-1"]}
    )
    with pytest.raises(GptDriverError, match="train split has no frames"):
        run_few_shot(no_train, tmp_path / "o", baselines_only())


# ---------------------------------------------------------------------------------------------
# With the language model (slow): time-limited training resumed, cells redone, ICL on the real model
# ---------------------------------------------------------------------------------------------


def tiny_language_model() -> TrainingConfig:
    return TrainingConfig(
        max_steps=2,
        batch_size=8,
        reasoning=False,
        word_vocab_size=300,
        eval_frames=0,
        evaluations=1,
        embedded=EmbeddedModelConfig(
            hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, max_positions=2048
        ),
    )


def with_language_model(**changes) -> FewShotConfig:
    return baselines_only(fractions=(0.5, 1.0), language_model=tiny_language_model(), plan_batch_size=8, **changes)


def test_fit_to_time_reaches_each_training_and_older_studies_still_compare():
    plain = with_language_model(max_minutes_per_run=5.0)
    fitted = with_language_model(max_minutes_per_run=5.0, fit_to_time=True)
    assert "fit_to_time" not in plain.settings()["language_model"]  # as studies recorded it before the option
    assert fitted.settings()["language_model"]["fit_to_time"] is True  # so the two refuse to mix
    reasoned = baselines_only(
        fractions=(0.5, 1.0), language_model=replace(tiny_language_model(), reasoning=True), max_minutes_per_run=5.0
    )
    assert "number_loss_weight" not in plain.settings()["language_model"]
    scored = baselines_only(
        language_model=replace(tiny_language_model(), number_loss_weight=2.0), max_minutes_per_run=5.0
    )
    assert scored.settings()["language_model"]["number_loss_weight"] == 2.0
    # Planned after weighed meta actions: a study planned before (no key) would refuse to mix.
    assert reasoned.settings()["meta_actions"] == "weighed"
    assert "meta_actions" not in plain.settings()  # trained without reasoning: nothing to weigh
    assert "meta_actions" not in baselines_only().settings()
    training = fitted.training_config()
    assert training.fit_to_time and training.max_minutes == 5.0


@pytest.fixture(scope="module")
def few_shot_run(tmp_path_factory):
    """A study with the language model: first stopped by the time limit, then finished."""
    root = tmp_path_factory.mktemp("few-shot-lm")
    data = write_data(root / "data")
    out = root / "out"
    stopped = run_few_shot(data, out, with_language_model(max_minutes_per_run=1e-5))
    stopped_markdown = stopped.markdown.read_text()
    finished = run_few_shot(data, out, with_language_model())
    return data, out, stopped, stopped_markdown, finished


@pytest.mark.slow
def test_time_limited_language_model_is_flagged_then_resumed(few_shot_run):
    _, out, stopped, stopped_markdown, finished = few_shot_run
    lm_cells = [c for c in stopped.cells if c["method"] == "language-model"]
    assert len(lm_cells) == 2 and not any(c["complete"] for c in lm_cells)
    assert all(c["training"]["steps"] < 2 for c in lm_cells)
    assert "time limit" in stopped_markdown and "*" in stopped_markdown
    assert finished.computed == 2 and finished.reused == 3  # only the unfinished language-model cells
    for cell in (c for c in finished.cells if c["method"] == "language-model"):
        assert cell["complete"] and cell["training"]["steps"] == 2
        assert cell["training"]["resumed_from"].endswith("checkpoint-1")
        assert cell["metrics"]["frames"] == 6 and cell["label"] == "GPT-Driver (embedded)"
        planned = (out / cell["predictions"]).read_text().splitlines()
        assert len(planned) == 6  # re-planned with the finished model, not appended to the old plans
    markdown = finished.markdown.read_text()
    assert "| GPT-Driver (embedded) |" in markdown and "time limit" not in markdown
    assert "invalid 50%" in markdown


@pytest.mark.slow
def test_deleted_cells_are_redone_without_retraining(few_shot_run, monkeypatch):
    data, out, _, _, finished = few_shot_run
    before = {(c["method"], c["fraction"]): c["metrics"] for c in finished.cells}
    for cell in ("language-model/fraction-0.5", "ego-mlp/fraction-1"):
        (out / "runs" / cell / "result.json").unlink()
    from gptdriver.planners.lm import training

    def no_training(*args, **kwargs):
        raise AssertionError("a finished language-model run must not be trained again")

    monkeypatch.setattr(training, "train_language_model", no_training)
    again = run_few_shot(data, out, with_language_model())
    assert (again.computed, again.reused) == (2, 3)
    after = {(c["method"], c["fraction"]): c["metrics"] for c in again.cells}
    assert after[("language-model", 0.5)]["l2"] == pytest.approx(before[("language-model", 0.5)]["l2"])


@pytest.mark.slow
def test_icl_through_the_real_local_model_warns_that_embedded_has_no_icl(few_shot_run, tmp_path, capsys):
    data, out, *_ = few_shot_run
    run = out / "runs" / "language-model" / "fraction-1" / "run"
    icl_out = tmp_path / "icl"
    args = [
        "experiment",
        "icl",
        "--data",
        str(data),
        "--model",
        str(run),
        "--finetuned",
        str(run),
        "--k",
        "2",
        "--limit",
        "3",
        "--out",
        str(icl_out),
        "--max-new-tokens",
        "8",
    ]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "no in-context ability" in captured.err
    table = (icl_out / "icl.md").read_text()
    assert "no in-context ability" in table and f"in-context ({run}, k=2, nearest)" in table
    metrics = json.loads((icl_out / "icl.json").read_text())
    rows = list(metrics["rows"].values())
    assert [r["frames"] for r in rows] == [3, 3]
    # The exemplars make the in-context prompts longer than the fine-tuned model's plain ones.
    assert rows[0]["mean_prompt_tokens"] > 2 * rows[1]["mean_prompt_tokens"]
    assert all(np.isfinite(r["l2"]["avg"]) for r in rows)
    assert main(args) == 0 and "planned 0 frames, 3 done before" in capsys.readouterr().out


def test_few_shot_cli_fine_tunes_the_shipped_checkpoint_unless_from_scratch(tmp_path, data, monkeypatch):
    from types import SimpleNamespace

    from gptdriver.experiments import few_shot
    from gptdriver.planners.lm.run import packaged_embedded_dir

    seen = []

    def record(data, out, config, **kwargs):
        seen.append(config.language_model)
        return SimpleNamespace(computed=0, reused=0, markdown="m", metrics="j", chart="c")

    monkeypatch.setattr(few_shot, "run_few_shot", record)
    args = ["experiment", "few-shot", "--data", str(data), "--out", str(tmp_path / "o")]
    assert main(args) == 0 and main(args + ["--from-scratch"]) == 0
    assert seen[0].init_from == str(packaged_embedded_dir()) and seen[1].init_from is None


def test_few_shot_can_plan_with_the_median_of_samples(tmp_path, data, monkeypatch):
    from types import SimpleNamespace

    from gptdriver.experiments import few_shot

    seen = []

    def record(data, out, config, **kwargs):
        seen.append(config)
        return SimpleNamespace(computed=0, reused=0, markdown="m", metrics="j", chart="c")

    monkeypatch.setattr(few_shot, "run_few_shot", record)
    args = ["experiment", "few-shot", "--data", str(data), "--out", str(tmp_path / "o"), "--seed", "4"]
    assert main(args) == 0 and main(args + ["--samples", "8", "--temperature", "0.5"]) == 0
    greedy, sampled = seen
    assert greedy.decoding().sampling() is None and "samples" not in greedy.settings()  # older studies still resume
    assert (sampled.decoding().samples, sampled.decoding().temperature, sampled.decoding().seed) == (8, 0.5, 4)
    assert (sampled.settings()["samples"], sampled.settings()["temperature"]) == (8, 0.5)
    assert (
        few_shot.language_model_label(sampled.language_model, sampled.samples)
        == "GPT-Driver (embedded, median of 8 samples)"
    )
