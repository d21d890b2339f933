"""``gptdriver info``: what a dataset holds (a report: it reads the meta actions of the language layer)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from gptdriver.dataset.store import describe, load_dataset
from gptdriver.language.meta_action import meta_action

NEIGHBOUR_RADIUS_M = 30.0


def neighbour_counts(frames) -> np.ndarray:
    """Objects within 30 m of the ego, per frame: (n_frames,) ints."""
    return np.array(
        [int(np.sum(np.hypot(f.objects.boxes[:, 0], f.objects.boxes[:, 1]) <= NEIGHBOUR_RADIUS_M)) for f in frames]
    )


INCOMPLETE_FUTURE = "(incomplete future)"


def meta_action_counts(frames) -> dict[str, int]:
    """Frames per meta action of the human future (GPT-Driver's rules), most common first; frames
    whose future is incomplete count under INCOMPLETE_FUTURE."""
    labels = Counter(meta_action(f) if np.all(f.truth.future_mask) else INCOMPLETE_FUTURE for f in frames)
    return dict(sorted(labels.items(), key=lambda item: (-item[1], item[0])))


def dataset_info(path: str | Path) -> dict:
    dataset = load_dataset(path)
    frames = dataset.frames
    summary = describe(frames, dataset.splits)
    counts = neighbour_counts(frames)
    summary["neighbours_within_30m"] = {
        "mean": round(float(counts.mean()), 3) if len(counts) else 0.0,
        "median": float(np.median(counts)) if len(counts) else 0.0,
        "max": int(counts.max()) if len(counts) else 0,
    }
    summary["meta_actions"] = meta_action_counts(frames)
    summary["path"] = str(dataset.path)
    summary["source_manifest"] = dataset.manifest.get("source")
    summary["map_note"] = dataset.manifest.get("map")
    return summary


def render_info(summary: dict, console: Console) -> None:
    console.print(
        f"[bold]{summary['path']}[/bold]: {summary['frames']} frames in {summary['scenes']} scenes "
        f"(source {summary['source_manifest']}), {summary['ego_crashes']} ego-crash frames"
    )
    if "frames_with_map" in summary:
        console.print(
            f"map: {summary['frames_with_map']} of {summary['frames']} frames have one; "
            f"{summary['map_skipped_lanes']} lanes skipped for bad geometry, "
            f"{summary['map_route_dead_ends']} routes end at a lane without successor"
            + ("" if summary["frames_with_map"] else f" ({summary.get('map_note') or 'the source gave no map'})")
        )
    n = summary["neighbours_within_30m"]
    console.print(f"neighbours within 30 m per frame: mean {n['mean']}, median {n['median']}, max {n['max']}")
    for key in ("splits", "sources", "commands", "meta_actions", "categories"):
        if key not in summary:
            continue
        table = Table(title=key.replace("_", " "), title_justify="left")
        table.add_column("name")
        table.add_column("frames" if key != "categories" else "objects", justify="right")
        table.add_column("share", justify="right")
        total = sum(summary[key].values()) or 1
        for name, count in summary[key].items():
            table.add_row(str(name), str(count), f"{100 * count / total:.1f}%")
        console.print(table)
