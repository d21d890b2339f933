"""The paper's Fig. 4: one frame in bird's-eye view beside the model's reasoning.

Left: the ego, the perceived objects as boxes with their predicted futures, the human trajectory
and the planned one, with the objects the model called notable highlighted. Right: the model's
thoughts and meta action as it wrote them.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from gptdriver.frames.categories import short_name  # noqa: E402
from gptdriver.frames.geometry import box_corners  # noqa: E402
from gptdriver.frames.types import Frame  # noqa: E402
from gptdriver.planners.base import Plan  # noqa: E402

_COORDINATE = re.compile(r"\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)")
# An object mentioned at (x, y) with two decimals is within this distance of its box centre.
_MATCH_RADIUS_M = 0.5


def notable_object_indices(frame: Frame, notable: list[str]) -> list[int]:
    """Indices of the frame's objects that the notable-object lines name, by category and position."""
    centres = frame.objects.boxes[:, :2]
    names = [short_name(c) for c in frame.objects.categories]
    chosen: list[int] = []
    for line in notable:
        match = _COORDINATE.search(line)
        if match is None or len(centres) == 0:
            continue
        point = np.array([float(match.group(1)), float(match.group(2))])
        distance = np.hypot(*(centres - point).T)
        same_kind = np.array([name in line for name in names])
        distance = np.where(same_kind, distance, np.inf) if same_kind.any() else distance
        best = int(np.argmin(distance))
        if distance[best] <= _MATCH_RADIUS_M and best not in chosen:
            chosen.append(best)
    return chosen


def draw_reasoning_figure(frame: Frame, plan: Plan | None, out: str | Path, view_m: float = 40.0) -> Path:
    """Write a PNG of ``frame`` with ``plan`` (may be None: the human trajectory alone)."""
    out = Path(out)
    fig, (bev, text_panel) = plt.subplots(1, 2, figsize=(12, 6.5), gridspec_kw={"width_ratios": [1, 1.1]})
    notable = set(notable_object_indices(frame, plan.notable_objects)) if plan else set()

    objects = frame.objects
    for index, corners in enumerate(box_corners(objects.boxes)):
        highlighted = index in notable
        bev.add_patch(
            Polygon(corners, closed=True, facecolor="tab:red" if highlighted else "lightgray",
                    edgecolor="darkred" if highlighted else "dimgray", alpha=0.8, zorder=2)
        )
        mask = objects.predicted_mask[index]
        if mask.any():
            path = np.vstack([objects.boxes[index, :2], objects.predicted_future[index][mask]])
            bev.plot(path[:, 0], path[:, 1], color="tab:red" if highlighted else "gray", lw=1, ls=":", zorder=2)

    ego = frame.ego
    ego_box = np.array([[0.0, 0.0, 0.0, ego.length, ego.width, 1.5, np.pi / 2]])
    bev.add_patch(Polygon(box_corners(ego_box)[0], closed=True, facecolor="tab:blue", edgecolor="navy", zorder=3))
    bev.plot(ego.history[:, 0], ego.history[:, 1], color="navy", lw=1, marker=".", label="history", zorder=3)

    human = np.vstack([[0.0, 0.0], frame.truth.future[frame.truth.future_mask]])
    bev.plot(human[:, 0], human[:, 1], color="tab:green", lw=2, marker="o", ms=3, label="human", zorder=4)
    if plan is not None and plan.trajectory is not None:
        planned = np.vstack([[0.0, 0.0], plan.trajectory])
        bev.plot(planned[:, 0], planned[:, 1], color="tab:orange", lw=2, marker="o", ms=3, label="planned", zorder=5)

    reach = max(view_m / 2, float(np.abs(human).max()) + 5)
    bev.set_xlim(-reach, reach)
    bev.set_ylim(-reach / 2, reach * 1.5)
    bev.set_aspect("equal")
    bev.set_xlabel("x (m, right)")
    bev.set_ylabel("y (m, forward)")
    bev.set_title(f"{frame.token}   command: {frame.command.value}", fontsize=9)
    bev.legend(loc="lower right", fontsize=8)
    bev.grid(alpha=0.3)

    text_panel.axis("off")
    if plan is None:
        body = "(no plan)"
    elif plan.text:
        body = plan.text
    else:
        body = f"Meta Action: {plan.meta_action or '-'}\nTrajectory: {np.round(plan.trajectory, 2).tolist() if plan.valid else plan.failure}"
    wrapped = "\n".join(textwrap.fill(line, 70) if line.strip() else "" for line in body.splitlines())
    if plan is not None and not plan.valid:
        wrapped += f"\n\n[invalid output: {plan.failure}]"
    text_panel.text(0.0, 1.0, wrapped, va="top", ha="left", family="monospace", fontsize=7.5, wrap=True)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
