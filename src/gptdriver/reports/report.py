"""A comparison report of several planners: ``report.md``, PNG charts and ``metrics.json``.

:func:`write_report` is what ``gptdriver report``, the experiments and the demo call.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from gptdriver.errors import GptDriverError
from gptdriver.evaluation.bootstrap import DEFAULT_RESAMPLES, SceneSpread, scene_spread
from gptdriver.evaluation.evaluate import FALLBACK, EvaluationResult
from gptdriver.io import write_json_atomically, write_text_atomically
from gptdriver.reports.charts import horizon_chart
from gptdriver.reports.tables import markdown_tables, spread_table

REPORT_FILE = "report.md"
METRICS_FILE = "metrics.json"
CHART_FILES = {"l2": "l2.png", "collision": "collision.png"}


@dataclass(frozen=True)
class ReportFiles:
    """What was written, and the spread over scenes (empty without ``scene_of``)."""

    markdown: Path
    metrics: Path
    charts: dict[str, Path]
    spread: dict[str, SceneSpread]


def write_json(path: Path, data) -> None:
    """Write a result's JSON atomically; NaN is refused. An unwritable path is a one-line error."""
    try:
        write_json_atomically(path, data, allow_nan=False)
    except OSError as exc:
        raise GptDriverError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_report(
    out_dir: str | Path,
    results: Mapping[str, EvaluationResult],
    title: str = "Open-loop planning results",
    scene_of: Mapping[str, str] | None = None,
    resamples: int = DEFAULT_RESAMPLES,
) -> ReportFiles:
    """Write the report of ``results`` (planner name -> result) into ``out_dir``. With ``scene_of``
    (frame token -> scene), it adds each planner's spread over scenes and its difference from the
    first planner (:mod:`~gptdriver.evaluation.bootstrap`), in the markdown and in ``metrics.json``
    under ``scene_bootstrap``."""
    if not results:
        raise GptDriverError("a report needs at least one evaluated planner")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GptDriverError(f"cannot create report directory {out_dir}: {exc.strerror or exc}") from None
    charts = {metric: horizon_chart(results, metric, out_dir / name) for metric, name in CHART_FILES.items()}
    first = next(iter(results.values()))
    notes = [
        f"- Convention: **{first.convention.value}**; collision method: **{first.collision_method.value}**."
        if all(
            r.convention is first.convention and r.collision_method is first.collision_method for r in results.values()
        )
        else "- Planners were evaluated in different conventions or collision methods; see the table.",
        "- L2 in metres, collision in percent of frames; avg is the mean of 1 s, 2 s and 3 s.",
        f"- Frames without a plan, with a failed plan or a malformed trajectory are invalid; the first table "
        f"fills them with the {FALLBACK} fallback (v * t along the ego velocity), the second leaves them out.",
        "- Frames without a complete 6-step human future are excluded; steps where the human trajectory "
        "itself collides never count as collisions.",
    ]
    spread = scene_spread(results, scene_of, resamples) if scene_of is not None and len(results) else {}
    snaps = {r.snap_below_m for r in results.values()}
    if snaps != {0.0}:
        notes.append(
            f"- Planned coordinates below {', '.join(f'{s:g}' for s in sorted(snaps))} m were zeroed (AD-MLP's snap)."
        )
    markdown = "\n\n".join(
        [
            f"# {title}",
            "\n".join(notes),
            markdown_tables(results),
            *([spread_table(spread)] if spread else []),
            "### Charts",
            f"![L2 by horizon]({CHART_FILES['l2']})\n\n![Collision by horizon]({CHART_FILES['collision']})",
        ]
    )
    markdown_path = out_dir / REPORT_FILE
    try:
        write_text_atomically(markdown_path, markdown + "\n")
    except OSError as exc:
        raise GptDriverError(f"cannot write {markdown_path}: {exc.strerror or exc}") from None
    metrics_path = out_dir / METRICS_FILE
    metrics = {name: result.to_dict() for name, result in results.items()}
    for name, row in spread.items():
        metrics[name]["scene_bootstrap"] = {"resamples": resamples, **row.to_dict()}
    write_json(metrics_path, metrics)
    return ReportFiles(markdown=markdown_path, metrics=metrics_path, charts=charts, spread=spread)
