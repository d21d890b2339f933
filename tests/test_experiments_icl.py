"""The in-context learning experiment: exemplar prompts, fine-tuned comparison, resuming, outputs, errors."""

from __future__ import annotations

import json

import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.dataset.predictions import read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.experiments.icl import EMBEDDED_WARNING, ICLConfig, run_icl
from gptdriver.planners.lm import run as runs
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend


def frames():
    made = []
    for scene in range(6):
        for step in range(3):
            made.append(
                make_frame(
                    token=f"s{scene}-{step}",
                    scene_id=f"scene-{scene}",
                    speed=3.0 + scene + 0.5 * step,
                    objects=[{"xy": (0.5, 10.0 + step)}] if step == 1 else [],
                )
            )
    return made


@pytest.fixture
def data(tmp_path):
    splits = {"train": [f"scene-{i}" for i in range(4)], "val": ["scene-4", "scene-5"]}
    return write_dataset(tmp_path / "data", frames(), source="test", splits=splits)


def planners():
    icl, finetuned = FixedAnswerBackend(name="icl"), FixedAnswerBackend(name="ft")
    return icl, finetuned, LanguageModelPlanner(icl), LanguageModelPlanner(finetuned)


def test_icl_prompts_k_exemplars_compares_with_fine_tuning_and_writes_the_table(tmp_path, data):
    icl, finetuned, icl_planner, finetuned_planner = planners()
    out = tmp_path / "icl"
    lines = []
    config = ICLConfig(model="fake", k=2, selection="random", seed=1)
    result = run_icl(data, out, config, planner=icl_planner, finetuned_planner=finetuned_planner, echo=lines.append)
    assert len(icl.prompts) == 6 and all(len(p.exemplars) == 2 for p in icl.prompts)
    assert all(p.exemplars == () for p in finetuned.prompts) and len(finetuned.prompts) == 6
    exemplars = json.loads((out / "exemplars.json").read_text())
    assert set(exemplars) == {f"s{s}-{i}" for s in (4, 5) for i in range(3)}
    assert all(
        len(tokens) == 2 and all(t.split("-")[0] in {"s0", "s1", "s2", "s3"} for t in tokens)
        for tokens in exemplars.values()
    )
    assert result.warnings == []
    names = list(result.results)
    assert names == ["in-context (fake, k=2, random)", "fine-tuned"]
    markdown = (out / "icl.md").read_text()
    for name, evaluation in result.results.items():
        assert f"| {name} | {evaluation.l2['1s']:.2f} | {evaluation.l2['2s']:.2f} |" in markdown
        assert evaluation.frames == 6 and evaluation.invalid == 0
    metrics = json.loads((out / "icl.json").read_text())
    assert metrics["rows"][names[0]]["l2"] == result.results[names[0]].l2
    assert metrics["rows"][names[1]]["mean_prompt_tokens"] > 0
    assert (out / "report.md").exists() and (out / "l2.png").exists() and (out / "collision.png").exists()
    assert any("planned 6 frames, 0 done before" in line for line in lines)


def test_icl_resumes_skipping_planned_frames(tmp_path, data):
    out = tmp_path / "icl"
    config = ICLConfig(model="fake", k=1, limit=4, batch_size=1)
    run_icl(data, out, config, planner=planners()[2])
    path = out / "icl.jsonl"
    kept = path.read_text().splitlines()[:2]
    path.write_text("\n".join(kept) + "\n")
    icl, _, icl_planner, _ = planners()
    lines = []
    run_icl(data, out, config, planner=icl_planner, echo=lines.append)
    assert len(icl.prompts) == 2 and len(read_predictions(path)) == 4
    assert any("planned 2 frames, 2 done before" in line for line in lines)
    with pytest.raises(GptDriverError, match=r"other settings \(k: 1 -> 2\)"):
        run_icl(data, out, ICLConfig(model="fake", k=2, limit=4), planner=icl_planner)
    # Plans made before local planners weighed their meta actions do not mix with new ones.
    settings_file = out / "experiment.json"
    record = json.loads(settings_file.read_text())
    assert record["settings"]["meta_actions"] == "weighed"
    del record["settings"]["meta_actions"]
    settings_file.write_text(json.dumps(record))
    with pytest.raises(GptDriverError, match=r"other settings \(meta_actions: None -> 'weighed'\)"):
        run_icl(data, out, config, planner=icl_planner)
    assert ICLConfig(model="openai:gpt-4o", k=1).settings()["meta_actions"] is None  # as recorded before


def test_embedded_model_gets_a_warning_in_console_and_report(tmp_path, data):
    run_dir = tmp_path / "embedded-run"
    runs.write_run_config(run_dir, runs.RunConfig(model="embedded", reasoning=True, prompt={}))
    lines = []
    result = run_icl(
        data, tmp_path / "icl", ICLConfig(model=str(run_dir), k=1), planner=planners()[2], echo=lines.append
    )
    assert result.warnings and "no in-context ability" in result.warnings[0]
    assert lines[0].startswith("warning: ") and EMBEDDED_WARNING in lines[0]
    assert "no in-context ability" in (tmp_path / "icl" / "icl.md").read_text()
    assert json.loads((tmp_path / "icl" / "icl.json").read_text())["warnings"] == result.warnings


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--selection", "closest"], "--selection must be nearest or random"),
        (["--split", "train"], "exemplars come from the train split"),
        (["--split", "test"], "no split 'test'"),
        (["--model", "missing-run"], "missing-run: no such run directory"),
        (["--model", "hf:"], "needs a path"),
    ],
)
def test_icl_cli_errors_are_one_line(tmp_path, data, capsys, extra, message):
    args = ["experiment", "icl", "--data", str(data), "--model", "embedded", "--out", str(tmp_path / "o")]
    assert main(args + extra) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_icl_needs_train_exemplars(tmp_path):
    only_val = write_dataset(tmp_path / "d", frames()[:3], source="test", splits={"train": [], "val": ["scene-0"]})
    with pytest.raises(GptDriverError, match="train split has no frame"):
        run_icl(only_val, tmp_path / "o", ICLConfig(model="fake"), planner=planners()[2])


def test_icl_over_an_openai_compatible_server_sends_exemplars_as_chat_turns(tmp_path, data, capsys, monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    mock = FastAPI()
    requests = []

    @mock.post("/v1/chat/completions")
    async def complete(request: Request) -> JSONResponse:
        body = await request.json()
        requests.append(body)
        answer = {"role": "assistant", "content": FixedAnswerBackend.answer()}
        usage = {"prompt_tokens": 10 * len(body["messages"]), "completion_tokens": 5, "total_tokens": 0}
        return JSONResponse({"object": "chat.completion", "choices": [{"index": 0, "message": answer}], "usage": usage})

    with ServerThread(mock) as server:
        args = [
            "experiment",
            "icl",
            "--data",
            str(data),
            "--model",
            "openai:base",
            "--base-url",
            server.base_url + "/v1",
            "--finetuned",
            "openai:ft:base:tuned",
            "--k",
            "2",
            "--limit",
            "3",
            "--out",
            str(tmp_path / "o"),
        ]
        assert main(args) == 0
    assert "warning" not in capsys.readouterr().err
    by_model = {name: [r for r in requests if r["model"] == name] for name in ("base", "ft:base:tuned")}
    assert len(by_model["base"]) == 3 and len(by_model["ft:base:tuned"]) == 3
    for body in by_model["base"]:
        assert [m["role"] for m in body["messages"]] == ["system", "user", "assistant", "user", "assistant", "user"]
        assert body["messages"][2]["content"].startswith("Thoughts:")  # a solved exemplar, reasoning included
    assert all([m["role"] for m in body["messages"]] == ["system", "user"] for body in by_model["ft:base:tuned"])
    metrics = json.loads((tmp_path / "o" / "icl.json").read_text())
    assert [row["mean_prompt_tokens"] for row in metrics["rows"].values()] == [60.0, 20.0]
    assert (tmp_path / "o" / "ledger-icl.jsonl").exists()
