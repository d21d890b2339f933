"""Closed-loop runs: files, resuming, parallel workers, the command line and its errors."""

import json

import pytest

import gptdriver.closedloop.runner as runner
from gptdriver.cli import main
from gptdriver.closedloop.episode import EpisodeConfig
from gptdriver.closedloop.runner import ClosedLoopConfig, episode_config, resolve_planner, run_closed_loop
from gptdriver.errors import GptDriverError
from gptdriver.planners.baselines import ConstantVelocityPlanner

TINY = EpisodeConfig(env="highway", duration_s=1.0, lanes=2, vehicles=3)
CV = ClosedLoopConfig(planner="baseline:constant-velocity", episode=TINY, seed=4)


def count_episodes(monkeypatch):
    calls = []
    real = runner.run_episode

    def counting(settings, planner, seed, **kwargs):
        calls.append(seed)
        return real(settings, planner, seed, **kwargs)

    monkeypatch.setattr(runner, "run_episode", counting)
    return calls


def test_a_run_writes_metrics_summary_and_per_plan_records(tmp_path):
    report = run_closed_loop(CV, 2, tmp_path, show_progress=False)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["episodes"] == 2 == len(metrics["per_episode"])
    for key in ("success_rate", "collisions", "mean_progress_m", "mean_speed", "mean_min_ttc_s", "mean_abs_jerk"):
        assert key in metrics
    assert metrics["success_rate"] == report["success_rate"]
    assert metrics["settings"]["planner"] == "baseline:constant-velocity"
    assert "| baseline:constant-velocity | 2 |" in (tmp_path / "summary.md").read_text()
    for episode in metrics["per_episode"]:
        lines = (tmp_path / "episodes" / f"seed-{episode['seed']:010d}.jsonl").read_text().splitlines()
        assert len(lines) == episode["plans"] == 2  # 1 s at one plan per 0.5 s
        record = json.loads(lines[0])
        assert len(record["plan"]) == 6 and record["fallback"] is False and record["command"] == "FORWARD"


def test_a_rerun_resumes_and_only_drives_the_missing_episodes(tmp_path, monkeypatch):
    calls = count_episodes(monkeypatch)
    first = run_closed_loop(CV, 2, tmp_path, show_progress=False)
    assert len(calls) == 2
    again = run_closed_loop(CV, 3, tmp_path, show_progress=False)
    assert len(calls) == 3
    assert again["per_episode"][:2] == first["per_episode"]
    # A damaged episode record is driven again.
    damaged = tmp_path / "episodes" / f"seed-{first['per_episode'][0]['seed']:010d}.json"
    damaged.write_text("{not json")
    run_closed_loop(CV, 3, tmp_path, show_progress=False)
    assert len(calls) == 4


def test_a_rerun_with_other_settings_is_refused(tmp_path):
    run_closed_loop(CV, 1, tmp_path, show_progress=False)
    other = ClosedLoopConfig(planner="idm", episode=TINY, seed=4)
    with pytest.raises(GptDriverError, match="planner differ"):
        run_closed_loop(other, 1, tmp_path, show_progress=False)


@pytest.mark.slow
def test_parallel_workers_give_the_same_episodes(tmp_path):
    serial = run_closed_loop(CV, 2, tmp_path / "serial", show_progress=False)
    parallel = run_closed_loop(CV, 2, tmp_path / "parallel", workers=2, show_progress=False)

    def strip(report):
        return [{**e, "mean_plan_latency_s": None, "p95_plan_latency_s": None} for e in report["per_episode"]]

    assert strip(serial) == strip(parallel)


def test_render_gif_writes_one_film_per_episode(tmp_path):
    import imageio.v3 as imageio

    run_closed_loop(CV, 1, tmp_path, render_gif=True, show_progress=False)
    (gif,) = (tmp_path / "episodes").glob("*.gif")
    frames = imageio.imread(gif, index=None)
    assert frames.shape[0] == 15  # 2 s warm-up + 1 s at 5 frames per second
    assert frames.shape[1:3] == (150, 600)


def test_presets_and_explicit_settings():
    dilu = episode_config(preset="dilu")
    assert (dilu.env, dilu.lanes, dilu.density, dilu.vehicles, dilu.duration_s) == ("highway", 4, 2.0, 15, 30.0)
    assert episode_config(preset="dilu", vehicles=5, duration_s=3.0).vehicles == 5
    with pytest.raises(GptDriverError, match="drives in highway"):
        episode_config("merge", preset="dilu")
    with pytest.raises(GptDriverError, match="unknown preset"):
        episode_config(preset="carla")
    with pytest.raises(GptDriverError, match="say where to drive"):
        episode_config()
    with pytest.raises(GptDriverError, match="fixed road layout"):
        episode_config("intersection", lanes=3)


def test_planner_specs(tmp_path):
    assert resolve_planner("idm") is None
    # A language-model run directory goes to the language planner's loader, as for `plan`.
    (tmp_path / "config.json").write_text(json.dumps({"planner": "language-model"}))
    with pytest.raises(GptDriverError, match="run format"):
        resolve_planner(str(tmp_path))
    assert isinstance(resolve_planner("baseline:constant-velocity"), ConstantVelocityPlanner)
    with pytest.raises(GptDriverError, match="must be trained first"):
        resolve_planner("baseline:ego-mlp")
    with pytest.raises(GptDriverError, match="unknown baseline"):
        resolve_planner("baseline:nope")


def run_cli(capsys, *args):
    code = main(["closed-loop", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_drives_and_reports(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--planner", "idm", "--env", "highway", "--vehicles", "3", "--lanes", "2", "--duration", "1"]
    code, stdout, _ = run_cli(capsys, *args, "--episodes", "1", "--out", str(out))
    assert code == 0
    assert "success 100% over 1 episodes" in stdout
    assert json.loads((out / "metrics.json").read_text())["episodes"] == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["--planner", "idm", "--env", "motorway"], "unknown environment 'motorway'"),
        (["--planner", "autopilot", "--env", "highway"], "autopilot: no such run directory"),
        (["--planner", "baseline:nope", "--env", "highway"], "unknown baseline 'nope'"),
        (["--planner", "baseline:ego-mlp", "--env", "highway"], "must be trained first"),
        (["--planner", "idm", "--preset", "dilu", "--env", "merge"], "drives in highway"),
        (["--planner", "idm", "--env", "highway", "--episodes", "0"], "--episodes must be positive"),
        (["--planner", "idm", "--env", "highway", "--duration", "-1"], "--duration must be positive"),
        (["--planner", "idm", "--env", "merge", "--density", "2"], "no vehicle density"),
        (["--planner", "idm", "--env", "highway", "--prediction", "noisy-gt"], "needs the logged future"),
        (["--planner", "idm", "--env", "highway", "--prediction", "oracle"], "unknown prediction model 'oracle'"),
        (
            ["--planner", "baseline:constant-velocity", "--env", "highway", "--samples", "2"],
            "applies to language-model planners",
        ),
        (
            ["--planner", "embedded", "--env", "highway", "--samples", "2", "--temperature", "0"],
            "temperature must be positive",
        ),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, message):
    code, _, stderr = run_cli(capsys, *args, "--out", str(tmp_path / "run"))
    assert code == 1
    assert message in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert "Traceback" not in stderr


@pytest.mark.slow
def test_a_saved_planner_directory_drives(tmp_path, capsys):
    from gptdriver.planners.registry import make_planner
    from gptdriver.testing.factory import make_frame

    frames = [make_frame(token=f"f{i}", scene_id=f"s{i % 4}", speed=10.0 + i) for i in range(16)]
    model = tmp_path / "ego-mlp"
    make_planner("ego-mlp", seed=0, max_epochs=2).fit(frames).save_pretrained(model)
    out = tmp_path / "run"
    args = ["--planner", str(model), "--env", "highway", "--vehicles", "3", "--duration", "1", "--episodes", "1"]
    code, stdout, stderr = run_cli(capsys, *args, "--out", str(out))
    assert code == 0, stderr
    assert json.loads((out / "metrics.json").read_text())["plans"] == 2


@pytest.mark.slow
def test_the_embedded_model_drives_with_sampled_trajectories_and_the_run_records_it(tmp_path, capsys):
    common = ["--planner", "embedded", "--env", "highway", "--vehicles", "3", "--duration", "1", "--episodes", "1"]
    sampled, greedy = tmp_path / "sampled", tmp_path / "greedy"
    code, stdout, stderr = run_cli(capsys, *common, "--samples", "3", "--out", str(sampled))
    assert code == 0, stderr
    assert json.loads((sampled / "metrics.json").read_text())["plans"] == 2
    recorded = json.loads((sampled / "run.json").read_text())
    assert (recorded["samples"], recorded["temperature"]) == (3, 0.6)
    # Greedy decoding records nothing (runs from before sampling existed resume), and the two never mix.
    assert run_cli(capsys, *common, "--out", str(greedy))[0] == 0
    assert "samples" not in json.loads((greedy / "run.json").read_text())
    code, _, stderr = run_cli(capsys, *common, "--out", str(sampled))
    assert code == 1 and "samples, temperature differ" in stderr


def test_cli_route_steering_is_recorded_and_a_rerun_without_it_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--planner", "baseline:constant-velocity", "--env", "highway", "--vehicles", "3", "--lanes", "2"]
    code, _, _ = run_cli(capsys, *args, "--duration", "2", "--episodes", "1", "--route-steering", "--out", str(out))
    assert code == 0
    assert json.loads((out / "run.json").read_text())["route_steering"] is True
    records = [
        json.loads(line) for path in (out / "episodes").glob("*.jsonl") for line in path.read_text().splitlines()
    ]
    assert records and all("route_followed" in record for record in records)
    code, _, stderr = run_cli(capsys, *args, "--duration", "2", "--episodes", "1", "--out", str(out))
    assert code != 0 and "route_steering" in stderr and len(stderr.strip().splitlines()) == 1


def test_cli_prediction_is_recorded_and_a_rerun_with_another_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--planner", "baseline:constant-velocity", "--env", "highway", "--vehicles", "3", "--lanes", "2"]
    args += ["--duration", "1", "--episodes", "1"]
    code, _, _ = run_cli(capsys, *args, "--out", str(out))
    assert code == 0
    assert json.loads((out / "run.json").read_text())["prediction"] == "constant-deceleration"  # the default
    code, _, stderr = run_cli(capsys, *args, "--prediction", "constant-velocity", "--out", str(out))
    assert code != 0 and "prediction" in stderr and len(stderr.strip().splitlines()) == 1
    assert episode_config("highway").simulation_config(seed=0).prediction_model().needs_motion
    # Constant velocity records nothing: runs made before the option drove with it, and resume.
    assert "prediction" not in episode_config("highway", prediction="constant-velocity").to_json()


def test_a_run_records_reflection_for_language_models_only():
    from dataclasses import replace

    embedded = ClosedLoopConfig(planner="embedded", episode=TINY)
    assert embedded.to_json()["reflection"] is True and embedded.decoding().reflection
    # Without it the record is what runs made before reflection existed wrote, so they resume.
    off = replace(embedded, reflection=False)
    assert "reflection" not in off.to_json() and not off.decoding().reflection
    assert "reflection" not in CV.to_json() and "reflection" not in replace(CV, planner="idm").to_json()
