"""Headless pictures of an episode: highway-env's own rendering (its lanes included), with the
current plan and the route of the planner's map drawn on.

The environment must be made with ``render_mode="rgb_array"`` and ``offscreen_rendering`` on, so
no display is needed. Frames are kept in memory and written as one GIF per episode (imageio).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PLAN_COLOUR = np.array([220, 40, 160], dtype=np.uint8)  # magenta: nothing else in highway-env uses it
ROUTE_COLOUR = np.array([40, 190, 230], dtype=np.uint8)  # cyan
_DOT_RADIUS_PX = 2
_ROUTE_RADIUS_PX = 1
_ROUTE_SPACING_M = 1.0


def prepare_headless(env, ego) -> None:
    """Make ``env`` render to arrays without a display, with the ego drawn in highway-env's ego colour.

    SDL's ``offscreen`` video driver needs no display server (highway-env draws nothing under the
    ``dummy`` driver, so that one will not do); a driver the user chose is kept.
    """
    import os

    from highway_env.vehicle.graphics import VehicleGraphics

    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    env.render_mode = "rgb_array"
    env.config["offscreen_rendering"] = True
    ego.color = VehicleGraphics.EGO_COLOR


class EpisodeFilm:
    """Collects rendered frames of one episode.

    every_n_steps: keep one frame per this many simulation steps (the GIF's frame rate is the
    simulation frequency divided by it).
    """

    def __init__(self, every_n_steps: int = 2):
        self.every_n_steps = max(1, int(every_n_steps))
        self.frames: list[np.ndarray] = []

    def maybe_capture(
        self, env, step: int, plan_points: np.ndarray | None, route_points: np.ndarray | None = None
    ) -> None:
        """Render the scene at simulation step ``step`` if it is one to keep.

        plan_points: (K, 2) world positions (highway-env frame) of the plan being tracked, drawn as
        dots; None draws no plan. route_points: (M, 2) world polyline of the route the planner's
        map gave, drawn as a thin cyan line under the plan; None draws none.
        """
        if step % self.every_n_steps:
            return
        image = np.array(env.render(), dtype=np.uint8, copy=True)  # (H, W, 3)
        surface = env.unwrapped.viewer.sim_surface if env.unwrapped.viewer is not None else None
        if surface is not None and route_points is not None and len(route_points) >= 2:
            pixels = [surface.vec2pix(point) for point in _densified(route_points)]
            _draw_dots(image, pixels, ROUTE_COLOUR, _ROUTE_RADIUS_PX)
        if surface is not None and plan_points is not None:
            _draw_dots(image, [surface.vec2pix(point) for point in plan_points])
        self.frames.append(image)

    def write_gif(self, path: Path, simulation_frequency: float) -> Path | None:
        """Write the frames to ``path`` as a looping GIF; None when nothing was captured."""
        if not self.frames:
            return None
        import imageio.v3 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        frame_ms = 1000.0 * self.every_n_steps / simulation_frequency  # the pillow plugin counts milliseconds
        imageio.imwrite(path, np.stack(self.frames), extension=".gif", duration=frame_ms, loop=0)
        return path


def _densified(points: np.ndarray) -> np.ndarray:
    """(M, 2) polyline resampled every metre, so that dots along it read as a line."""
    points = np.asarray(points, dtype=np.float64)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    stations = np.arange(0.0, along[-1] + 1e-9, _ROUTE_SPACING_M)
    return np.column_stack([np.interp(stations, along, points[:, 0]), np.interp(stations, along, points[:, 1])])


def _draw_dots(
    image: np.ndarray, pixels: list[tuple[int, int]], colour: np.ndarray = PLAN_COLOUR, radius: int = _DOT_RADIUS_PX
) -> None:
    """Paint small squares centred on (column, row) pixels that fall inside ``image``."""
    height, width = image.shape[:2]
    for column, row in pixels:
        top, bottom = max(row - radius, 0), min(row + radius + 1, height)
        left, right = max(column - radius, 0), min(column + radius + 1, width)
        if top < bottom and left < right:
            image[top:bottom, left:right] = colour
