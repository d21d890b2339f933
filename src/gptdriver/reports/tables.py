"""Evaluation results as tables: Markdown for reports, rich for the terminal.

L2 in metres and collision in percent, with two decimals as the papers print them. Every table
says which frames it covers: all frames with invalid plans filled by the fallback, or valid only.
"""

from __future__ import annotations

from collections.abc import Mapping

from rich.table import Table

from gptdriver.evaluation.bootstrap import Interval, SceneSpread
from gptdriver.evaluation.evaluate import FALLBACK, EvaluationResult, GroupMetrics
from gptdriver.evaluation.metrics import HORIZON_KEYS


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _metric_cells(group: GroupMetrics) -> list[str]:
    return [_number(group.l2[key]) for key in HORIZON_KEYS] + [_number(group.collision[key]) for key in HORIZON_KEYS]


_METRIC_HEADERS = [f"L2 {key} (m)" for key in HORIZON_KEYS] + [f"Col. {key} (%)" for key in HORIZON_KEYS]


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = [
        "| " + " | ".join(headers) + " |",
        "|" + "|".join("---" if i == 0 else "---:" for i in range(len(headers))) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def markdown_tables(results: Mapping[str, EvaluationResult]) -> str:
    """The comparison tables of a report: fallback-filled, valid only, invalid shares."""
    filled = [
        [name, r.convention.value, r.collision_method.value, str(r.frames), *_metric_cells(r.overall)]
        for name, r in results.items()
    ]
    valid = [[name, str(r.valid_only.frames), *_metric_cells(r.valid_only)] for name, r in results.items()]
    invalid = [
        [
            name,
            str(r.invalid),
            f"{100 * r.invalid_share:.2f}",
            "; ".join(f"{reason}: {count}" for reason, count in r.invalid_reasons.items()) or "-",
        ]
        for name, r in results.items()
    ]
    return "\n\n".join(
        [
            f"### All frames (invalid plans filled by the {FALLBACK} fallback)",
            markdown_table(["planner", "convention", "collision", "frames", *_METRIC_HEADERS], filled),
            "### Valid plans only",
            markdown_table(["planner", "frames", *_METRIC_HEADERS], valid),
            "### Invalid plans",
            markdown_table(["planner", "invalid", "share (%)", "reasons"], invalid),
        ]
    )


def _slashed(values: dict[str, float | None]) -> str:
    """Paper style: 1s/2s/3s/avg in one cell."""
    return "/".join(_number(values[key]) for key in HORIZON_KEYS)


def _headline_table(result: EvaluationResult) -> Table:
    table = Table(
        title=f"{result.convention.value} convention, {result.collision_method.value} collision: "
        f"{result.invalid} of {result.frames} plans invalid ({100 * result.invalid_share:.2f} %), "
        f"filled by the {FALLBACK} fallback",
        title_justify="left",
    )
    table.add_column("metric")
    table.add_column("on")
    table.add_column("frames", justify="right")
    for key in HORIZON_KEYS:
        table.add_column(key, justify="right")
    for label, group in (("all, invalid filled", result.overall), ("valid only", result.valid_only)):
        table.add_row("L2 (m)", label, str(group.frames), *(_number(group.l2[k]) for k in HORIZON_KEYS))
        table.add_row("collision (%)", label, str(group.frames), *(_number(group.collision[k]) for k in HORIZON_KEYS))
    return table


def _breakdown_table(title: str, first_column: str, groups: Mapping[str, GroupMetrics]) -> Table:
    table = Table(title=f"{title}: 1s/2s/3s/avg, invalid plans filled", title_justify="left")
    table.add_column(first_column, overflow="fold")
    for header in ("frames", "invalid", "L2 (m)", "collision (%)"):
        table.add_column(header, justify="right", no_wrap=True)
    for label, group in groups.items():
        table.add_row(label, str(group.frames), str(group.invalid), _slashed(group.l2), _slashed(group.collision))
    return table


def result_tables(result: EvaluationResult) -> list[Table]:
    """Terminal tables for one result: headline, by command, by meta action (where available)."""
    tables = [_headline_table(result), _breakdown_table("by mission command", "command", result.by_command)]
    if result.by_meta_action is not None:
        tables.append(_breakdown_table("by meta action of the human future", "meta action", result.by_meta_action))
    return tables


def spread_table(spread: Mapping[str, SceneSpread]) -> str:
    """A markdown table of :func:`~gptdriver.evaluation.bootstrap.scene_spread`'s result (the first
    planner is the reference)."""
    if not spread:
        return ""
    reference = next(iter(spread))
    scenes = next(iter(spread.values())).scenes
    lines = [
        f"### Spread over scenes (95 % bootstrap over {scenes} scenes; differences against {reference})",
        "",
        f"| planner | L2 avg (m) | minus {reference} | collision avg (%) | minus {reference} |",
        "|---|---|---|---|---|",
    ]
    for name, row in spread.items():
        lines.append(
            f"| {name} | {_shown(row.l2)} | {_shown(row.l2_difference, signed=True)} | {_shown(row.collision)} | "
            f"{_shown(row.collision_difference, signed=True)} |"
        )
    return "\n".join(lines)


def _shown(interval: Interval | None, signed: bool = False) -> str:
    if interval is None:
        return ""
    number = "{:+.2f}" if signed else "{:.2f}"
    return f"{number.format(interval.mean)} ({number.format(interval.low)} .. {number.format(interval.high)})"
