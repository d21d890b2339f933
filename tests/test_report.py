"""Reports: ``write_report`` and ``gptdriver report`` write report.md, PNG charts and metrics.json."""

from __future__ import annotations

import json

import pytest

from gptdriver.cli import main
from gptdriver.dataset import write_dataset
from gptdriver.dataset.predictions import write_predictions
from gptdriver.errors import GptDriverError
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.frames.plan import Plan
from gptdriver.reports.report import write_report
from gptdriver.testing import make_frame

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def frames():
    return [
        make_frame(token=f"f{i}", scene_id=f"s{i}", speed=2.0 + i, objects=[{"xy": (0.0, 9.0 + i)}]) for i in range(6)
    ]


def plans(offset, skip=()):
    return {f.token: Plan(f.token, f.truth.future + [offset, 0.0]) for f in frames() if f.token not in skip}


def test_write_report_puts_every_number_in_the_table_charts_and_json(tmp_path):
    results = {
        "close": evaluate_plans(frames(), plans(0.25), "stp3"),
        "far": evaluate_plans(frames(), plans(2.0, skip=("f1",)), "stp3"),
    }
    files = write_report(tmp_path / "report", results, title="Test report")
    markdown = files.markdown.read_text()
    assert markdown.startswith("# Test report") and "Convention: **stp3**" in markdown
    for name, result in results.items():
        for value in (*result.l2.values(), *result.collision.values(), *result.valid_only.l2.values()):
            assert f"{value:.2f}" in markdown
        assert f"| {name} |" in markdown
    assert "missing: 1" in markdown and "16.67" in markdown  # far's invalid share
    for path in files.charts.values():
        assert path.read_bytes().startswith(PNG_SIGNATURE) and path.stat().st_size > 5000
    assert f"]({files.charts['l2'].name})" in markdown
    metrics = json.loads(files.metrics.read_text())
    assert metrics["far"] == json.loads(json.dumps(results["far"].to_dict()))


def test_write_report_needs_results():
    with pytest.raises(GptDriverError, match="at least one"):
        write_report("unused", {})


@pytest.fixture
def data(tmp_path):
    splits = {"train": [], "val": [f"s{i}" for i in range(6)]}
    return write_dataset(tmp_path / "d", frames(), source="test", splits=splits)


def test_report_cli_names_planners_by_file_or_name(tmp_path, capsys, data):
    a, b = tmp_path / "cv.jsonl", tmp_path / "gpt.jsonl"
    write_predictions(a, plans(0.5).values())
    write_predictions(b, plans(1.5).values())
    out = tmp_path / "r"
    assert main(["report", "--data", str(data), "--pred", str(a), "--pred", str(b), "--out", str(out)]) == 0
    assert set(json.loads((out / "metrics.json").read_text())) == {"cv", "gpt"}
    assert "cv: L2 avg 0.50 m" in capsys.readouterr().out
    code = main(
        [
            "report",
            "--data",
            str(data),
            "--pred",
            str(a),
            "--pred",
            str(b),
            "--name",
            "A",
            "--name",
            "B",
            "--convention",
            "any",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"A", "B"} and metrics["B"]["convention"] == "any"
    assert (out / "l2.png").exists() and (out / "collision.png").exists() and (out / "report.md").exists()


def test_report_cli_errors(tmp_path, capsys, data):
    a = tmp_path / "x" / "plans.jsonl"
    b = tmp_path / "y" / "plans.jsonl"
    write_predictions(a, plans(0.5).values())
    write_predictions(b, plans(0.5).values())
    out = str(tmp_path / "r")
    code = main(["report", "--data", str(data), "--pred", str(a), "--pred", str(b), "--out", out])
    assert code == 1 and "plans repeats; name them with --name" in capsys.readouterr().err
    code = main(["report", "--data", str(data), "--pred", str(a), "--name", "A", "--name", "B", "--out", out])
    assert code == 1 and "2 --name for 1 --pred" in capsys.readouterr().err
