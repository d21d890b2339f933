"""``gptdriver plan --model openai:...`` against our own OpenAI-compatible server on loopback."""

import functools
import json

import pytest

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.serving.app import create_app
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend


def test_plan_through_an_openai_compatible_server_resumes_from_its_ledger(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-not-a-real-key")
    frames = [make_frame(f"f{i}", f"s{i}", speed=5.0 + i) for i in range(6)]
    data = write_dataset(
        tmp_path / "data", frames, source="test", splits={"train": [], "val": [f"s{i}" for i in range(6)]}
    )
    out = tmp_path / "preds.jsonl"
    fake = FixedAnswerBackend()
    with ServerThread(create_app(fake, model_name="gptdriver")) as server:
        argv = [
            "plan",
            "--model",
            "openai:gptdriver",
            "--base-url",
            server.base_url + "/v1",
            "--data",
            str(data),
            "--out",
            str(out),
            "--batch-size",
            "4",
        ]
        assert main(argv) == 0
        records = [json.loads(line) for line in out.read_text().splitlines()]
        assert [r["token"] for r in records] == [f"f{i}" for i in range(6)]
        assert all(r["trajectory"] is not None and len(r["trajectory"]) == 6 for r in records)
        assert out.with_suffix(".ledger.jsonl").exists()
        served = len(fake.prompts)
        # A rerun plans nothing again and sends no request.
        assert main(argv) == 0
        assert len(fake.prompts) == served
        assert "sk-test-not-a-real-key" not in out.read_text() + out.with_suffix(".ledger.jsonl").read_text()


def test_plan_with_openai_needs_a_key(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    data = write_dataset(tmp_path / "data", [make_frame()], source="test", splits={"train": [], "val": ["scene-0"]})
    assert main(["plan", "--model", "openai:gpt-4o-mini", "--data", str(data), "--out", str(tmp_path / "p.jsonl")]) == 1
    assert "OPENAI_API_KEY" in capsys.readouterr().err


def test_plan_with_openai_refuses_a_proposal_blend(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    data = write_dataset(tmp_path / "data", [make_frame()], source="test", splits={"train": [], "val": ["scene-0"]})
    out = tmp_path / "p.jsonl"
    command = ["plan", "--model", "openai:gpt-4o-mini", "--data", str(data), "--out", str(out)]
    command += ["--proposal-blend", "0.5"]
    assert main(command) == 1
    assert "reads no learned proposal" in capsys.readouterr().err and not out.exists()


def _dead_base_url() -> str:
    """A loopback URL where nothing listens (connections are refused at once)."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"


@pytest.fixture()
def quick_retries(monkeypatch):
    """One retry after 1 ms, so a dead server fails a prompt in milliseconds."""
    from gptdriver.planners.lm import openai_backend

    monkeypatch.setattr(
        openai_backend, "RetryPolicy", functools.partial(openai_backend.RetryPolicy, max_retries=1, base_delay_s=0.001)
    )


def _records(out):
    return [json.loads(line) for line in out.read_text().splitlines()]


def test_frames_failed_in_transit_exit_non_zero_and_are_retried_by_the_rerun(
    tmp_path, monkeypatch, capsys, quick_retries
):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-key-1234")
    frames = [make_frame(f"f{i}", f"s{i}", speed=5.0 + i) for i in range(5)]
    data = write_dataset(
        tmp_path / "data", frames, source="test", splits={"train": [], "val": [f"s{i}" for i in range(5)]}
    )
    out = tmp_path / "preds.jsonl"
    common = ["plan", "--model", "openai:gptdriver", "--data", str(data), "--out", str(out), "--batch-size", "2"]

    assert main(common + ["--base-url", _dead_base_url()]) == 1
    err = capsys.readouterr().err
    assert "5 of 5 frames" in err and "transport" in err and "rerunning" in err and "Traceback" not in err
    records = _records(out)
    assert len(records) == 5 and all(
        r["trajectory"] is None and r["failure"].startswith("backend_error:") for r in records
    )

    # --keep-failed leaves them final: nothing is asked.
    fake = FixedAnswerBackend()
    with ServerThread(create_app(fake, model_name="gptdriver")) as server:
        assert main(common + ["--base-url", server.base_url + "/v1", "--keep-failed"]) == 0
        assert fake.prompts == []
        # The default retries every one of them, once, and the file holds each frame once.
        assert main(common + ["--base-url", server.base_url + "/v1"]) == 0
        assert len(fake.prompts) == 5
        assert "5 of them retried after failing in transit" in capsys.readouterr().out
        records = _records(out)
        assert sorted(r["token"] for r in records) == [f"f{i}" for i in range(5)]
        assert all(r["trajectory"] is not None for r in records)
        # Finished work is not redone.
        assert main(common + ["--base-url", server.base_url + "/v1"]) == 0
        assert len(fake.prompts) == 5


class _UnparseableBackend(FixedAnswerBackend):
    @staticmethod
    def answer(reasoning: bool = True) -> str:
        return "I would rather not drive today."


def test_failures_of_the_models_answer_stay_final(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-key-1234")
    frames = [make_frame(f"f{i}", f"s{i}") for i in range(3)]
    data = write_dataset(
        tmp_path / "data", frames, source="test", splits={"train": [], "val": [f"s{i}" for i in range(3)]}
    )
    out = tmp_path / "preds.jsonl"
    fake = _UnparseableBackend()
    with ServerThread(create_app(fake, model_name="gptdriver")) as server:
        argv = [
            "plan",
            "--model",
            "openai:gptdriver",
            "--base-url",
            server.base_url + "/v1",
            "--data",
            str(data),
            "--out",
            str(out),
        ]
        assert main(argv) == 0  # answered: not a transport failure
        assert all(r["trajectory"] is None and not r["failure"].startswith("backend_error") for r in _records(out))
        asked = len(fake.prompts)
        assert main(argv) == 0
        assert len(fake.prompts) == asked


def test_a_prompt_too_long_for_the_served_model_is_final_not_a_transport_failure(tmp_path, monkeypatch):
    from gptdriver.serving.context import PromptBudget

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-key-1234")
    frames = [make_frame(f"f{i}", f"s{i}") for i in range(2)]
    data = write_dataset(tmp_path / "data", frames, source="test", splits={"train": [], "val": ["s0", "s1"]})
    out = tmp_path / "preds.jsonl"
    fake = FixedAnswerBackend()
    tiny = PromptBudget(max_prompt_tokens=3, count_tokens=lambda prompt: len(prompt.user.split()))
    with ServerThread(create_app(fake, model_name="gptdriver", prompt_budget=tiny)) as server:
        argv = [
            "plan",
            "--model",
            "openai:gptdriver",
            "--base-url",
            server.base_url + "/v1",
            "--data",
            str(data),
            "--out",
            str(out),
        ]
        assert main(argv) == 0
        records = _records(out)
        assert all(
            r["failure"].startswith("prompt_too_long:") and "maximum context length" in r["failure"] for r in records
        )
        assert main(argv) == 0 and fake.prompts == []  # final: never asked again, never reached the model
