"""Closed-loop films draw the route of the planner's map under the plan."""

import numpy as np

from gptdriver.closedloop.episode import EpisodeConfig, run_episode
from gptdriver.closedloop.render import PLAN_COLOUR, ROUTE_COLOUR
from gptdriver.planners.baselines import LaneVelocityPlanner


def _pixels_of(image: np.ndarray, colour: np.ndarray) -> int:
    return int(np.sum(np.all(image == colour, axis=-1)))


def test_the_film_shows_the_route_once_the_planner_drives():
    settings = EpisodeConfig(env="highway", duration_s=1.0, lanes=2, vehicles=3)
    result = run_episode(settings, LaneVelocityPlanner(), 4, render=True)
    frames = result.film.frames
    assert _pixels_of(frames[0], ROUTE_COLOUR) == 0  # the warm-up: nothing planned yet
    last = frames[-1]
    assert _pixels_of(last, ROUTE_COLOUR) > 20 and _pixels_of(last, PLAN_COLOUR) > 0
    # The lane-velocity planner drove on its lane's route: no plan failed for want of a map.
    assert result.metrics.planner_failures == 0
