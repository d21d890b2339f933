"""The few-shot study's outputs: the paper's Table 2 in Markdown, every number as JSON, and a chart
of avg L2 and collision rate against the training fraction."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from gptdriver.evaluation.evaluate import FALLBACK
from gptdriver.evaluation.metrics import HORIZON_KEYS
from gptdriver.experiments.common import fraction_label
from gptdriver.io import write_text_atomically
from gptdriver.reports.report import write_json
from gptdriver.reports.tables import markdown_table

MARKDOWN_FILE = "few_shot.md"
METRICS_FILE = "few_shot.json"
CHART_FILE = "few_shot.png"
_KIND_ORDER = {"analytic": 0, "learned": 1, "language-model": 2}


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _methods(cells: Sequence[dict]) -> list[tuple[str, str, str]]:
    """(method, label, kind) in table order: analytic references, learned baselines, the language model."""
    seen: dict[str, tuple[str, str, str]] = {}
    for cell in cells:
        seen.setdefault(cell["method"], (cell["method"], cell["label"], cell["kind"]))
    return sorted(seen.values(), key=lambda m: _KIND_ORDER.get(m[2], 3))


def cell_table(cells: Sequence[dict], fractions: Sequence[float]) -> dict[str, dict[float, dict | None]]:
    """method -> fraction -> its cell (analytic baselines: the reference cell at every fraction)."""
    table: dict[str, dict[float, dict | None]] = {}
    for method, _, kind in _methods(cells):
        mine = [c for c in cells if c["method"] == method]
        if kind == "analytic":
            table[method] = {f: mine[0] for f in fractions}
        else:
            by_fraction = {c["fraction"]: c for c in mine}
            table[method] = {f: by_fraction.get(f) for f in fractions}
    return table


def write_few_shot_report(
    out: Path,
    cells: Sequence[dict],
    config,
    *,
    train_scenes: int,
    subsets: Mapping[float, set[str]],
    val_frames: int,
) -> tuple[Path, Path, Path]:
    """Write few_shot.md, few_shot.json and few_shot.png into ``out``; returns their paths."""
    fractions = list(config.fractions)
    table = cell_table(cells, fractions)
    labels = {method: label for method, label, _ in _methods(cells)}
    kinds = {method: kind for method, _, kind in _methods(cells)}
    chart = fraction_chart(table, labels, kinds, fractions, out / CHART_FILE)

    def value(cell: dict | None, metric: str) -> str:
        if cell is None:
            return "-"
        metrics = cell["metrics"]
        number = 100 * metrics["invalid_share"] if metric == "invalid" else metrics[metric]["avg"]
        return _number(number) + ("" if cell.get("complete", True) else "*")

    headers = ["method"] + [f"{name} {fraction_label(f)}" for name in ("L2", "Col.", "invalid") for f in fractions]
    rows = [
        [labels[method] + (" (no training)" if kinds[method] == "analytic" else "")]
        + [value(by_fraction[f], metric) for metric in ("l2", "collision", "invalid") for f in fractions]
        for method, by_fraction in table.items()
    ]
    detail_headers = ["method", "fraction", "train scenes", "train frames"]
    detail_headers += [f"L2 {k} (m)" for k in HORIZON_KEYS] + [f"Col. {k} (%)" for k in HORIZON_KEYS]
    detail_headers += ["invalid (%)", "train (s)", "plan (s)"]
    details = []
    for cell in sorted(cells, key=lambda c: (_KIND_ORDER.get(c["kind"], 3), c["method"], c["fraction"] or 0.0)):
        metrics = cell["metrics"]
        details.append(
            [
                labels[cell["method"]] + ("" if cell.get("complete", True) else "*"),
                "-" if cell["fraction"] is None else fraction_label(cell["fraction"]),
                str(cell["train_scenes"]),
                str(cell["train_frames"]),
                *(_number(metrics["l2"][k]) for k in HORIZON_KEYS),
                *(_number(metrics["collision"][k]) for k in HORIZON_KEYS),
                f"{100 * metrics['invalid_share']:.2f}",
                f"{cell['seconds']['train']:.0f}",
                f"{cell['seconds']['plan']:.0f}",
            ]
        )
    sizes = ", ".join(f"{fraction_label(f)}: {len(subsets[f])}" for f in fractions)
    notes = [
        f"- Trained on shares of the {train_scenes} train scenes, sampled by scene with seed {config.seed}; "
        f"every method at a fraction trains on the same scenes ({sizes} scenes).",
        f"- Scored on the {val_frames} val frames with a complete human future: "
        f"convention **{config.convention}**, collision "
        f"**{config.collision}**; L2 in metres, collision in percent; avg is the mean of 1 s, 2 s and 3 s.",
        "- Analytic baselines learn nothing: one evaluation, repeated in every column, as a reference.",
        f"- invalid: share of val frames without a usable plan (an answer that did not parse, a failed "
        f"request); the L2 and collision columns fill them with the {FALLBACK} fallback.",
    ]
    if any(not c.get("complete", True) for c in cells):
        notes.append(
            "- \\* training stopped at the time limit (--max-minutes-per-run); rerun the command to continue it."
        )
    missing = [f"{labels[m]} at {fraction_label(f)}" for m, row in table.items() for f, c in row.items() if c is None]
    if missing:
        notes.append(f"- Not run yet: {', '.join(missing)}.")
    markdown = "\n\n".join(
        [
            "# Few-shot motion planning (the paper's Table 2)",
            "\n".join(notes),
            "### Avg. L2 (m), avg. collision (%) and invalid plans (%) by training fraction",
            markdown_table(headers, rows),
            "### Every cell",
            markdown_table(detail_headers, details),
            f"![Avg. L2 and collision against the training fraction]({CHART_FILE})",
        ]
    )
    markdown_path = out / MARKDOWN_FILE
    write_text_atomically(markdown_path, markdown + "\n")
    metrics_path = out / METRICS_FILE
    write_json(
        metrics_path,
        {
            "experiment": "few-shot",
            "settings": config.settings(),
            "fractions": fractions,
            "train_scenes_total": train_scenes,
            "train_scenes": {f"{f:g}": len(subsets[f]) for f in fractions},
            "val_frames": val_frames,
            "table": {
                method: {
                    f"{f:g}": None
                    if cell is None
                    else {
                        "l2_avg": cell["metrics"]["l2"]["avg"],
                        "collision_avg": cell["metrics"]["collision"]["avg"],
                        "invalid_share": cell["metrics"]["invalid_share"],
                        "complete": cell.get("complete", True),
                    }
                    for f, cell in row.items()
                }
                for method, row in table.items()
            },
            "cells": list(cells),
        },
    )
    return markdown_path, metrics_path, chart


def fraction_chart(
    table: Mapping[str, Mapping[float, dict | None]],
    labels: Mapping[str, str],
    kinds: Mapping[str, str],
    fractions: Sequence[float],
    path: Path,
) -> Path:
    """Avg L2 and avg collision against the training fraction (log axis), a line per method;
    analytic baselines as dashed horizontal references."""
    figure = Figure(figsize=(11.0, 4.2), dpi=120)
    FigureCanvasAgg(figure)
    panels = figure.subplots(1, 2)
    for axes, metric, label in zip(panels, ("l2", "collision"), ("avg. L2 (m)", "avg. collision (%)")):
        for number, (method, by_fraction) in enumerate(table.items()):
            color = f"C{number % 10}"  # the same colour for a method in both panels
            points = [(f, c["metrics"][metric]["avg"]) for f, c in by_fraction.items() if c is not None]
            points = [(f, v) for f, v in points if v is not None]
            if not points:
                continue
            xs, ys = zip(*points)
            if kinds[method] == "analytic":
                axes.plot(
                    [min(fractions), max(fractions)], [ys[0], ys[0]], ls="--", lw=1, color=color, label=labels[method]
                )
            else:
                axes.plot(xs, ys, marker="o", lw=2, color=color, label=labels[method])
        if len(fractions) > 1 and min(fractions) > 0:
            axes.set_xscale("log")
        axes.set_xticks(list(fractions), [fraction_label(f) for f in fractions])
        axes.minorticks_off()
        axes.set_xlabel("share of the train scenes")
        axes.set_ylabel(label)
        axes.grid(alpha=0.3)
    panels[0].set_title("Few-shot planning: avg. L2")
    panels[1].set_title("Few-shot planning: avg. collision")
    panels[0].legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
