"""The paper's Fig. 4: one frame in bird's-eye view beside the model's reasoning.

Left: the road where the frame has a map (lane edges, dashed centrelines, the route highlighted),
the ego, the perceived objects as boxes with their predicted futures, the human trajectory and the
planned one, with the objects the model called notable highlighted. Right: the model's thoughts and
meta action as it wrote them.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from gptdriver.frames.categories import short_name
from gptdriver.frames.geometry import box_corners
from gptdriver.frames.plan import Plan
from gptdriver.frames.roadmap import RoadMap
from gptdriver.frames.types import Frame

# "car at (0.50,12.00)": an optional category word, then a point. A line may name several objects.
_MENTION = re.compile(r"(?:([A-Za-z_]+)\s+at\s*)?\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)")
# An object mentioned at (x, y) with two decimals is within this distance of its box centre.
_MATCH_RADIUS_M = 0.5


def notable_object_indices(frame: Frame, notable: list[str]) -> list[int]:
    """Indices of the frame's objects that the notable-object lines name, in mention order.

    A mention names the object of its category (when it gives one the frame has) whose centre is
    nearest its point, if within 0.5 m; each object is named at most once.
    """
    centres = frame.objects.boxes[:, :2]
    names = np.array([short_name(c) for c in frame.objects.categories])
    chosen: list[int] = []
    if len(centres) == 0:
        return chosen
    for line in notable:
        for match in _MENTION.finditer(line):
            point = np.array([float(match.group(2)), float(match.group(3))])
            distance = np.hypot(*(centres - point).T)
            same_kind = names == match.group(1)
            if same_kind.any():  # an unknown or missing category word: match by position alone
                distance = np.where(same_kind, distance, np.inf)
            best = int(np.argmin(distance))
            if distance[best] <= _MATCH_RADIUS_M and best not in chosen:
                chosen.append(best)
    return chosen


ROUTE_COLOUR = "tab:cyan"


def draw_lanes(axes, road_map: RoadMap | None) -> None:
    """Draw a map's lanes under everything else: edges in grey, centrelines dashed, and the route's
    centreline as a wide translucent band. Draws nothing for None."""
    if road_map is None:
        return
    for lane in road_map.lanes:
        for edge in lane.edges():
            axes.plot(edge[:, 0], edge[:, 1], color="darkgray", lw=0.8, zorder=0.5)
        axes.plot(lane.centreline[:, 0], lane.centreline[:, 1], color="lightgray", lw=0.6, ls="--", zorder=0.6)
    route = road_map.route_centreline()
    if len(route):
        axes.plot(
            route[:, 0],
            route[:, 1],
            color=ROUTE_COLOUR,
            lw=6,
            alpha=0.35,
            solid_capstyle="round",
            label="route",
            zorder=0.7,
        )


def draw_reasoning_figure(
    frame: Frame, plan: Plan | None, out: str | Path, view_m: float = 40.0, note: str | None = None
) -> Path:
    """Write a PNG of ``frame`` with ``plan`` (may be None: the human trajectory alone).

    note: a line added under the title (e.g. why the frame was picked). Drawn on matplotlib's Agg
    canvas directly, so it works headless and leaves pyplot's global state alone.
    """
    out = Path(out)
    fig = Figure(figsize=(12, 6.5))
    FigureCanvasAgg(fig)
    bev, text_panel = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.1]})
    notable = set(notable_object_indices(frame, plan.notable_objects)) if plan else set()
    draw_lanes(bev, frame.observation.road_map)

    objects = frame.objects
    for index, corners in enumerate(box_corners(objects.boxes)):
        highlighted = index in notable
        # Notable objects drawn over the others, so an overlapping box never hides one.
        bev.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor="tab:red" if highlighted else "lightgray",
                edgecolor="darkred" if highlighted else "dimgray",
                alpha=0.8,
                zorder=2.5 if highlighted else 2,
            )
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
    shown = human
    if plan is not None and plan.trajectory is not None:
        planned = np.vstack([[0.0, 0.0], plan.trajectory])
        bev.plot(planned[:, 0], planned[:, 1], color="tab:orange", lw=2, marker="o", ms=3, label="planned", zorder=5)
        shown = np.vstack([human, planned])

    reach = max(view_m / 2, float(np.abs(shown).max()) + 5)
    bev.set_xlim(-reach, reach)
    bev.set_ylim(-reach / 2, reach * 1.5)
    bev.set_aspect("equal")
    bev.set_xlabel("x (m, right)")
    bev.set_ylabel("y (m, forward)")
    title = f"{frame.token}   command: {frame.command.value}"
    bev.set_title(title if note is None else f"{title}\n{note}", fontsize=9)
    bev.legend(loc="lower right", fontsize=8)
    bev.grid(alpha=0.3)

    text_panel.axis("off")
    if plan is None:
        body = "(no plan)"
    elif plan.text:
        body = plan.text
    else:
        body = (
            f"Meta Action: {plan.meta_action or '-'}\n"
            f"Trajectory: {np.round(plan.trajectory, 2).tolist() if plan.valid else plan.failure}"
        )
    wrapped = "\n".join(textwrap.fill(line, 70) if line.strip() else "" for line in body.splitlines())
    if plan is not None and not plan.valid:
        wrapped += f"\n\n[invalid output: {plan.failure}]"
    text_panel.text(0.0, 1.0, wrapped, va="top", ha="left", family="monospace", fontsize=7.5, wrap=True)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return out
