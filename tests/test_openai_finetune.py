"""OpenAI fine-tuning against a mock of the files and fine-tuning API, on loopback."""

from __future__ import annotations

import json

import pytest
from fastapi import FastAPI, File, Form, HTTPException, Request, UploadFile

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.openai_finetune import JOB_FILE, TRAINING_FILE, OpenAIFinetuneConfig, finetune_openai
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame

SECRET = "sk-test-finetune-0123456789SECRET"


class MockFineTuningAPI:
    """Just enough of OpenAI's /v1/files and /v1/fine_tuning/jobs: a job validates, runs for
    ``polls_to_finish`` status checks, then ends with ``outcome``."""

    def __init__(self, polls_to_finish: int = 2, outcome: str = "succeeded"):
        self.polls_to_finish = polls_to_finish
        self.outcome = outcome
        self.uploads: dict[str, bytes] = {}
        self.jobs: dict[str, dict] = {}
        self.created: list[dict] = []  # the bodies of job creations
        self.polls: dict[str, int] = {}
        self.authorizations: set[str] = set()
        self.app = FastAPI()
        self._routes()

    def _routes(self) -> None:
        app = self.app

        @app.middleware("http")
        async def remember_key(request: Request, call_next):
            self.authorizations.add(request.headers.get("authorization", ""))
            return await call_next(request)

        @app.post("/v1/files")
        async def upload(file: UploadFile = File(...), purpose: str = Form(...)) -> dict:
            if purpose != "fine-tune":
                raise HTTPException(400, f"purpose {purpose!r}")
            file_id = f"file-{len(self.uploads) + 1}"
            self.uploads[file_id] = await file.read()
            return {
                "id": file_id,
                "object": "file",
                "bytes": len(self.uploads[file_id]),
                "created_at": 0,
                "filename": file.filename,
                "purpose": purpose,
                "status": "processed",
            }

        @app.post("/v1/fine_tuning/jobs")
        async def create(request: Request) -> dict:
            body = await request.json()
            if body.get("training_file") not in self.uploads:
                raise HTTPException(400, "unknown training_file")
            self.created.append(body)
            job_id = f"ftjob-{len(self.jobs) + 1}"
            self.jobs[job_id] = {
                "id": job_id,
                "object": "fine_tuning.job",
                "created_at": 0,
                "error": None,
                "fine_tuned_model": None,
                "finished_at": None,
                "hyperparameters": {"n_epochs": "auto"},
                "model": body["model"],
                "organization_id": "org-test",
                "result_files": [],
                "seed": body.get("seed", 0),
                "status": "validating_files",
                "trained_tokens": None,
                "training_file": body["training_file"],
                "validation_file": None,
            }
            self.polls[job_id] = 0
            return self.jobs[job_id]

        @app.get("/v1/fine_tuning/jobs")
        async def list_jobs() -> dict:
            return {"object": "list", "data": list(self.jobs.values()), "has_more": False}

        @app.get("/v1/fine_tuning/jobs/{job_id}")
        async def retrieve(job_id: str) -> dict:
            job = self._job(job_id)
            self.polls[job_id] += 1
            if job["status"] not in ("succeeded", "failed") and self.polls[job_id] >= self.polls_to_finish:
                job["status"] = self.outcome
                if self.outcome == "succeeded":
                    job["fine_tuned_model"] = f"ft:{job['model']}:org-test::{job_id}"
                    job["trained_tokens"] = 1234
                else:
                    job["error"] = {"code": "invalid_file", "message": "line 3 has no assistant message", "param": None}
            elif job["status"] == "validating_files":
                job["status"] = "running"
            return job

        @app.get("/v1/fine_tuning/jobs/{job_id}/events")
        async def events(job_id: str) -> dict:
            job = self._job(job_id)
            messages = [f"poll {n}" for n in range(self.polls[job_id], 0, -1)]  # newest first, as OpenAI lists
            data = [
                {
                    "id": f"{job_id}-ev{n}",
                    "object": "fine_tuning.job.event",
                    "created_at": 0,
                    "level": "info",
                    "message": m,
                }
                for n, m in zip(range(len(messages), 0, -1), messages)
            ]
            return {"object": "list", "data": data, "has_more": False, "status": job["status"]}

    def _job(self, job_id: str) -> dict:
        if job_id not in self.jobs:
            raise HTTPException(404, f"no job {job_id}")
        return self.jobs[job_id]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    frames = [make_frame(f"s{s}-f{f}", f"scene-{s}", speed=4.0 + s) for s in range(5) for f in range(2)]
    path = tmp_path_factory.mktemp("data") / "ds"
    write_dataset(path, frames, source="test", splits={"train": [f"scene-{s}" for s in range(4)], "val": ["scene-4"]})
    return path


@pytest.fixture
def api(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    mock = MockFineTuningAPI()
    with ServerThread(mock.app) as server:
        mock.base_url = server.base_url + "/v1"
        yield mock


def settings(dataset, **changes) -> OpenAIFinetuneConfig:
    return OpenAIFinetuneConfig(**{"data": str(dataset), "model": "gpt-4o-mini-2024-07-18", "seed": 3, **changes})


def test_export_upload_create_poll_and_record(api, dataset, tmp_path):
    lines: list[str] = []
    out = tmp_path / "run"
    record = finetune_openai(
        settings(dataset, suffix="gd", n_epochs=2), out, base_url=api.base_url, poll_seconds=0, echo=lines.append
    )
    assert record.fine_tuned_model == "ft:gpt-4o-mini-2024-07-18:org-test::ftjob-1"
    saved = json.loads((out / JOB_FILE).read_text())
    assert saved["fine_tuned_model"] == record.fine_tuned_model and saved["status"] == "succeeded"
    assert saved["job_id"] == "ftjob-1" and saved["training_file_id"] == "file-1" and saved["examples"] == 8
    # What was uploaded is the exported file: one chat per training frame, OpenAI's format.
    uploaded = api.uploads["file-1"]
    assert uploaded == (out / TRAINING_FILE).read_bytes()
    rows = [json.loads(line) for line in uploaded.decode().splitlines()]
    assert len(rows) == 8 and all(
        [m["role"] for m in row["messages"]] == ["system", "user", "assistant"] for row in rows
    )
    (body,) = api.created
    assert body["suffix"] == "gd" and body["seed"] == 3
    assert body["method"]["supervised"]["hyperparameters"] == {"n_epochs": 2}
    assert any("running" in line for line in lines) and any("poll 1" in line for line in lines)
    assert "plan with --model openai:ft:gpt-4o-mini-2024-07-18" in lines[-1]


def test_a_fraction_tunes_on_fewer_scenes(api, dataset, tmp_path):
    record = finetune_openai(
        settings(dataset, fraction=0.5), tmp_path / "run", base_url=api.base_url, poll_seconds=0, echo=lambda _: None
    )
    assert record.examples == 4  # 2 of the 4 training scenes, 2 frames each


def test_rerunning_polls_the_recorded_job_instead_of_starting_another(api, dataset, tmp_path):
    out = tmp_path / "run"
    started = finetune_openai(settings(dataset), out, base_url=api.base_url, wait=False, echo=lambda _: None)
    assert started.job_id == "ftjob-1" and started.status == "validating_files" and started.fine_tuned_model is None
    lines: list[str] = []
    finished = finetune_openai(settings(dataset), out, base_url=api.base_url, poll_seconds=0, echo=lines.append)
    assert finished.fine_tuned_model is not None
    assert len(api.uploads) == 1 and len(api.jobs) == 1
    assert lines[0].startswith("resuming")
    # Once it succeeded, a rerun only reports the model.
    again = finetune_openai(settings(dataset), out, base_url=api.base_url, echo=lambda _: None)
    assert again.fine_tuned_model == finished.fine_tuned_model and sum(api.polls.values()) == 2


def test_a_job_created_but_not_recorded_is_adopted(api, dataset, tmp_path):
    out = tmp_path / "run"
    finetune_openai(settings(dataset), out, base_url=api.base_url, wait=False, echo=lambda _: None)
    record = json.loads((out / JOB_FILE).read_text())
    record.update(job_id=None, status=None)  # as if killed right after the job was created
    (out / JOB_FILE).write_text(json.dumps(record))
    finished = finetune_openai(settings(dataset), out, base_url=api.base_url, poll_seconds=0, echo=lambda _: None)
    assert finished.job_id == "ftjob-1" and len(api.jobs) == 1 and len(api.uploads) == 1


def test_a_failed_job_is_an_error_with_openais_reason(api, dataset, tmp_path):
    api.outcome = "failed"
    out = tmp_path / "run"
    with pytest.raises(GptDriverError, match="ftjob-1 failed: line 3 has no assistant message"):
        finetune_openai(settings(dataset), out, base_url=api.base_url, poll_seconds=0, echo=lambda _: None)
    assert json.loads((out / JOB_FILE).read_text())["status"] == "failed"
    with pytest.raises(GptDriverError, match="failed"):
        finetune_openai(settings(dataset), out, base_url=api.base_url, echo=lambda _: None)
    assert len(api.jobs) == 1


def test_polling_stops_at_the_deadline(api, dataset, tmp_path):
    api.polls_to_finish = 10_000
    with pytest.raises(GptDriverError, match="still running; rerun"):
        finetune_openai(
            settings(dataset),
            tmp_path / "run",
            base_url=api.base_url,
            poll_seconds=0.05,
            max_wait_s=0.2,
            echo=lambda _: None,
        )


def test_a_run_directory_with_other_settings_is_refused(api, dataset, tmp_path):
    out = tmp_path / "run"
    finetune_openai(settings(dataset), out, base_url=api.base_url, wait=False, echo=lambda _: None)
    with pytest.raises(GptDriverError, match=r"fraction: 1.0 recorded, 0.5 now"):
        finetune_openai(settings(dataset, fraction=0.5), out, base_url=api.base_url, echo=lambda _: None)


def test_the_key_reaches_the_api_and_nothing_else(api, dataset, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "finetune-openai",
            "--data",
            str(dataset),
            "--out",
            str(out),
            "--base-url",
            api.base_url,
            "--poll-seconds",
            "0",
            "--seed",
            "3",
        ]
    )
    printed = capsys.readouterr()
    assert code == 0 and "fine-tuned model: ft:" in printed.out
    assert api.authorizations == {f"Bearer {SECRET}"}
    for path in out.iterdir():
        assert SECRET not in path.read_text()
    assert SECRET not in printed.out + printed.err


def test_api_errors_are_one_line_errors(api, dataset, tmp_path, capsys):
    code = main(
        [
            "finetune-openai",
            "--data",
            str(dataset),
            "--out",
            str(tmp_path / "run"),
            "--model",
            "no-such",
            "--base-url",
            api.base_url + "/nowhere",
            "--poll-seconds",
            "0",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1 and "OpenAI API" in err and "404" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--fraction", "0"], "--fraction must be in (0, 1]"),
        (["--n-epochs", "0"], "--n-epochs must be at least 1"),
        (["--suffix", "x" * 65], "--suffix must have 1 to 64"),
        (["--split", "nope"], "no split 'nope'"),
    ],
)
def test_bad_arguments_are_one_line_errors(api, dataset, tmp_path, capsys, args, message):
    code = main(
        ["finetune-openai", "--data", str(dataset), "--out", str(tmp_path / "run"), "--base-url", api.base_url, *args]
    )
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err
    assert not api.uploads


def test_a_missing_dataset_is_a_one_line_error(api, tmp_path, capsys):
    code = main(
        [
            "finetune-openai",
            "--data",
            str(tmp_path / "missing"),
            "--out",
            str(tmp_path / "run"),
            "--base-url",
            api.base_url,
        ]
    )
    assert code == 1 and "no such dataset directory" in capsys.readouterr().err


def test_without_a_key_openai_is_refused(monkeypatch, dataset, tmp_path, capsys):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    code = main(["finetune-openai", "--data", str(dataset), "--out", str(tmp_path / "run")])
    assert code == 1 and "OPENAI_API_KEY" in capsys.readouterr().err
