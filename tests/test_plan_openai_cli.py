"""``gptdriver plan --model openai:...`` against our own OpenAI-compatible server on loopback."""

import json

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.serving.app import create_app
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend


def test_plan_through_an_openai_compatible_server_resumes_from_its_ledger(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-not-a-real-key")
    frames = [make_frame(f"f{i}", f"s{i}", speed=5.0 + i) for i in range(6)]
    data = write_dataset(tmp_path / "data", frames, source="test", splits={"train": [], "val": [f"s{i}" for i in range(6)]})
    out = tmp_path / "preds.jsonl"
    fake = FixedAnswerBackend()
    with ServerThread(create_app(fake)) as server:
        argv = ["plan", "--model", "openai:gptdriver", "--base-url", server.base_url + "/v1", "--data", str(data),
                "--out", str(out), "--batch-size", "4"]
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
