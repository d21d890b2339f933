"""One closed-loop episode: a planner drives the ego in highway-env, replanning every 0.5 s.

The loop, at highway-env's simulation frequency (10 Hz by default):

1. Every 0.5 s the road is recorded (:class:`~gptdriver.sources.highway.recorder.VehicleRecorder`)
   and the current moment becomes an Observation with the same converter as ``gptdriver simulate``
   (:func:`~gptdriver.sources.highway.convert.observation_at`), its objects predicted braking at the
   rate they brake now (``--prediction constant-deceleration``, the default) or at constant
   velocity: nothing live knows the future.
2. The planner plans 6 waypoints. A failed or malformed plan is replaced by the constant-velocity
   baseline's plan and counted.
3. Every simulation step, :class:`~gptdriver.closedloop.controller.PlanTracker` turns the current
   plan into acceleration and steering, sent through highway-env's ``ContinuousAction``.

**History padding.** A planner needs 2 s of history. The scene is built by the data source
(:func:`~gptdriver.sources.highway.ego.build_scene`, the same traffic as ``simulate``) and its
IDM/MOBIL "human" ego drives the first 2 s (the warm-up) before the planner takes over; the
metrics count from the take-over on. ``--planner idm`` lets that human driver keep driving: the
reference the data was made of.

**Control interface.** highway-env applies an agent's action only at the policy frequency, so the
env is switched to ``ContinuousAction`` with the policy frequency equal to the simulation
frequency: one ``env.step`` per simulation step. The intersection spawns traffic once per
``env.step``; its spawn probability is divided by the steps per 0.5 s to keep the same traffic.

An episode ends after its duration, at the ego's first collision (as in DiLu), when the ego
arrives (the env terminates) or when it is about to leave the map.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from gptdriver.closedloop.controller import PlanTracker, TrackedPlan, ego_to_world, plan_to_world
from gptdriver.closedloop.metrics import EgoTrace, EpisodeMetrics, episode_metrics, ttc_to_leader
from gptdriver.closedloop.render import EpisodeFilm, prepare_headless
from gptdriver.dataset.predictions import reflection_record
from gptdriver.frames.plan import Plan
from gptdriver.frames.roadmap import follow_route
from gptdriver.frames.types import FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS, Observation
from gptdriver.planners.base import Planner
from gptdriver.sources.highway.config import SAMPLE_HZ, SimulationConfig

WARMUP_SECONDS = HISTORY_STEPS * STEP_SECONDS  # 2 s of history before the first plan
LEGACY_PREDICTION = "constant-velocity"  # what every run drove with before --prediction existed
GIF_FPS = 5


@dataclass(frozen=True)
class EpisodeConfig:
    """What one episode simulates; the same settings and seed give the same episode.

    env: highway, merge, roundabout or intersection.
    duration_s: seconds driven by the planner after the 2 s warm-up.
    lanes, density, vehicles: traffic settings; None takes the data source's defaults.
    simulation_frequency: Hz, a multiple of 2; the controller runs at this rate.
    route_steering: where a plan stays in the route's lane, track the lane's centreline at the
        plan's progress instead of the plan's own path (:func:`~gptdriver.frames.roadmap.follow_route`).
    prediction: the objects' predicted futures the planner sees: constant-deceleration (a car
        that is slowing keeps slowing until it stops), constant-turn-rate (and keeps turning), or
        constant-velocity, as the simulated data is written; nothing live knows the future, so not
        noisy-gt.
    """

    env: str
    duration_s: float = 30.0
    lanes: int | None = None
    density: float | None = None
    vehicles: int | None = None
    simulation_frequency: int = 10
    route_steering: bool = False
    prediction: str = "constant-deceleration"

    def simulation_config(self, seed: int) -> SimulationConfig:
        """The data source's config for this episode (validated, defaults filled in)."""
        return SimulationConfig(
            env=self.env,
            scenes=1,
            seed=seed,
            lanes=self.lanes,
            vehicles_count=self.vehicles,
            vehicles_density=self.density,
            # 3 s past the end: highway-env never truncates the episode itself, and the source's
            # check that a scene has room for a 3 s future holds.
            duration=WARMUP_SECONDS + self.duration_s + FUTURE_STEPS * STEP_SECONDS,
            simulation_frequency=self.simulation_frequency,
            prediction=self.prediction,
        ).resolved()

    def to_json(self) -> dict:
        # What runs made before these settings existed did records nothing, so they still resume:
        # no route steering, and constant-velocity predictions.
        values = asdict(self)
        if not self.route_steering:
            del values["route_steering"]
        if self.prediction == LEGACY_PREDICTION:
            del values["prediction"]
        return values


@dataclass
class EpisodeResult:
    """An episode's metrics, its per-plan records (JSON-ready) and its film (if rendered)."""

    metrics: EpisodeMetrics
    ended: str
    steps: list[dict]
    film: EpisodeFilm | None = None


class _PlannerControl:
    """Mixed into the source's human-driver class: drives itself until ``autopilot`` is switched off.

    With the autopilot off, the actions ContinuousAction sends (dicts of acceleration and steering)
    are applied, and ``road.act()``'s per-step call without an action keeps them. The lane the ego
    is in is published as its target lane, which is what the traffic's MOBIL reads of its intent.
    """

    autopilot = True

    def act(self, action=None):
        if self.autopilot:
            super().act(action)
        elif isinstance(action, dict):
            from highway_env.vehicle.kinematics import Vehicle

            Vehicle.act(self, action)

    def step(self, dt: float) -> None:
        super().step(dt)
        if not self.autopilot:
            self.target_lane_index = self.lane_index
            self._advance_route()

    def _advance_route(self) -> None:
        """Drop the route's roads already driven, as the autopilot's ``follow_road`` would."""
        roads = [tuple(index[:2]) for index in self.route or []]
        here = tuple(self.lane_index[:2])
        if here in roads:
            self.route = self.route[roads.index(here) :]


@functools.cache
def _planner_controlled(driver_class: type) -> type:
    return type(f"PlannerControlled{driver_class.__name__}", (_PlannerControl, driver_class), {})


def _take_control_of(env, ego):
    """Put a planner-controllable copy of the source's ego in its place on the road."""
    controlled = _planner_controlled(type(ego)).create_from(ego)
    road = env.road
    road.vehicles[road.vehicles.index(ego)] = controlled
    env.controlled_vehicles = [controlled]
    return controlled


def _use_continuous_actions(env, tracker: PlanTracker, simulation_frequency: int) -> None:
    steps_per_sample = simulation_frequency // SAMPLE_HZ
    settings = {
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": tracker.acceleration_range,
            "steering_range": tracker.steering_range,
        },
        "policy_frequency": simulation_frequency,
    }
    if "spawn_probability" in env.config:
        settings["spawn_probability"] = env.config["spawn_probability"] / steps_per_sample
    env.configure(settings)
    env.define_spaces()


def _lane_heading(vehicle) -> float:
    longitudinal, _ = vehicle.lane.local_coordinates(vehicle.position)
    return float(vehicle.lane.heading_at(longitudinal))


def _ttc_ahead(road, ego) -> float:
    """Time to collision with the vehicle ahead in the ego's lane (inf if none or opening).

    The leader is the nearest vehicle ahead whose centre lies within the ego's current lane
    (``road.neighbour_vehicles`` also returns vehicles of the next lane over on curved roads).
    """
    lane = ego.lane
    ego_s, _ = lane.local_coordinates(ego.position)
    leader, leader_s = None, math.inf
    for other in road.vehicles:
        if other is ego:
            continue
        s, lateral = lane.local_coordinates(other.position)
        if ego_s < s < leader_s and abs(lateral) <= lane.width_at(s) / 2:
            leader, leader_s = other, s
    if leader is None:
        return math.inf
    return ttc_to_leader(leader_s - ego_s - (leader.LENGTH + ego.LENGTH) / 2, ego.speed, leader.speed)


def _checked_trajectory(plan: Plan | None) -> tuple[np.ndarray | None, str | None]:
    """The plan's (6, 2) trajectory if usable, else None and why."""
    if plan is None:
        return None, "the planner returned no plan"
    if plan.trajectory is None:
        return None, plan.failure or "the planner failed"
    trajectory = np.asarray(plan.trajectory, dtype=np.float64)
    if trajectory.shape != (FUTURE_STEPS, 2) or not np.all(np.isfinite(trajectory)):
        return None, f"unusable trajectory of shape {trajectory.shape}"
    return trajectory, None


class _Planning:
    """Asks the planner, falls back to constant velocity, and keeps the per-plan records."""

    def __init__(self, planner: Planner):
        from gptdriver.planners.baselines import ConstantVelocityPlanner

        self.planner = planner
        self.fallback = ConstantVelocityPlanner()
        self.records: list[dict] = []
        self.failures = 0
        self.latencies: list[float] = []

    def plan(self, observation: Observation, elapsed_s: float, ego_world: dict) -> np.ndarray:
        started = time.perf_counter()
        plans = self.planner.plan([observation])
        latency = time.perf_counter() - started
        plan = plans[0] if plans else None
        trajectory, failure = _checked_trajectory(plan)
        if failure is not None:
            self.failures += 1
            trajectory = self.fallback.plan([observation])[0].trajectory
        self.latencies.append(latency)
        reflection = getattr(plan, "reflection", None)  # what self-reflection did, where it fired
        self.records.append(
            {
                "token": observation.token,
                "time_s": round(elapsed_s, 6),
                "command": observation.command.value,
                "ego": ego_world,
                "objects": len(observation.objects),
                "plan": np.round(trajectory, 4).tolist(),
                "fallback": failure is not None,
                "failure": failure,
                "text": getattr(plan, "text", None),
                "meta_action": getattr(plan, "meta_action", None),
                "notable_objects": list(getattr(plan, "notable_objects", None) or []),
                "latency_s": round(latency, 6),
                "reflection": None if reflection is None else reflection_record(reflection),
            }
        )
        return trajectory


def _ego_record(ego) -> dict:
    """The ego's world state for the per-plan records (highway-env frame, y down)."""
    return {
        "x": round(float(ego.position[0]), 4),
        "y": round(float(ego.position[1]), 4),
        "heading": round(float(ego.heading), 6),
        "speed": round(float(ego.speed), 4),
    }


class _TraceRecorder:
    """Collects the ego's state every simulation step into an :class:`EgoTrace`."""

    FIELDS = ("positions", "speeds", "headings", "lane_headings", "crashed", "on_road", "ttc")

    def __init__(self):
        self.values: dict[str, list] = {name: [] for name in self.FIELDS}

    def record(self, road, ego) -> None:
        for name, value in zip(
            self.FIELDS,
            (
                ego.position.copy(),
                float(ego.speed),
                float(ego.heading),
                _lane_heading(ego),
                bool(ego.crashed),
                bool(ego.on_road),
                _ttc_ahead(road, ego),
            ),
        ):
            self.values[name].append(value)

    def trace(self, dt: float) -> EgoTrace:
        return EgoTrace(dt=dt, **{name: np.array(values) for name, values in self.values.items()})


def run_episode(
    settings: EpisodeConfig,
    planner: Planner | None,
    seed: int,
    *,
    render: bool = False,
    edit_scene: Callable[[object, object], None] | None = None,
) -> EpisodeResult:
    """Drive one episode. ``planner`` None lets the IDM/MOBIL human driver drive (``--planner idm``).

    edit_scene: called as ``edit_scene(env, ego)`` once the scene is built, before anything is
    recorded, to stage a situation (clear the road, park a car ahead).
    """
    from gptdriver.sources.highway.convert import observation_at
    from gptdriver.sources.highway.ego import build_scene, leaving_map, route_command
    from gptdriver.sources.highway.recorder import VehicleRecorder

    config = settings.simulation_config(seed)
    env, source_ego, _route = build_scene(config, seed)
    ego = _take_control_of(env, source_ego)
    tracker = PlanTracker(vehicle_length=float(ego.LENGTH))
    _use_continuous_actions(env, tracker, settings.simulation_frequency)
    if edit_scene is not None:
        edit_scene(env, ego)
    film = None
    if render:
        prepare_headless(env, ego)
        film = EpisodeFilm(every_n_steps=max(1, settings.simulation_frequency // GIF_FPS))

    recorder = VehicleRecorder(f"closed-loop-{settings.env}-{seed}", ego)
    recorder.record(env.road, env.time)
    prediction = config.prediction_model()
    planning = _Planning(planner) if planner is not None else None
    expert_records: list[dict] = []  # the IDM's states, where there are no plans to record
    trace = _TraceRecorder()
    dt = 1.0 / settings.simulation_frequency
    steps_per_sample = settings.simulation_frequency // SAMPLE_HZ
    warmup_steps = HISTORY_STEPS * steps_per_sample
    total_steps = warmup_steps + int(round(settings.duration_s * settings.simulation_frequency))

    tracked: TrackedPlan | None = None
    route_world: np.ndarray | None = None  # the last observation's route, for the film
    plan_step = warmup_steps
    ended = "duration"
    for step in range(total_steps + 1):
        if step and step % steps_per_sample == 0:
            recorder.record(env.road, env.time)
        driving = step >= warmup_steps
        if driving:
            trace.record(env.road, ego)
            if ego.crashed:
                ended = "collision"
                break
            if step == total_steps:
                break
            if leaving_map(ego):
                ended = "left the map"
                break
            if (step - warmup_steps) % steps_per_sample == 0:
                elapsed_s = (step - warmup_steps) * dt
                if planning is None:
                    expert_records.append({"time_s": round(elapsed_s, 6), "ego": _ego_record(ego), "plan": None})
                else:
                    if ego.autopilot:  # hand over from the human driver
                        ego.autopilot = False
                        tracker.reset(steering=float(ego.action.get("steering", 0.0)))
                    command = route_command(ego)
                    observation = observation_at(
                        recorder.log,
                        len(recorder.log) - 1,
                        command=command,
                        prediction=prediction,
                        rng=np.random.default_rng([seed, step]),
                        source=config.source,
                        object_range_m=config.object_range_m,
                    )
                    trajectory = planning.plan(observation, elapsed_s, _ego_record(ego))
                    if settings.route_steering:
                        followed = follow_route(trajectory, observation.road_map)
                        planning.records[-1]["route_followed"] = followed is not None
                        trajectory = trajectory if followed is None else followed
                    tracked = plan_to_world(trajectory, ego.position.copy(), float(ego.heading))
                    plan_step = step
                    if film is not None and observation.road_map is not None and observation.road_map.route:
                        route_world = ego_to_world(
                            observation.road_map.route_centreline(), ego.position.copy(), float(ego.heading)
                        )
        if film is not None:
            film.maybe_capture(env, step, None if tracked is None else tracked.points[1:], route_world)
        action = np.zeros(2)
        if tracked is not None:
            elapsed_in_plan = (step - plan_step) * dt
            action = tracker.normalised(
                *tracker.control(tracked, elapsed_in_plan, ego.position, float(ego.heading), float(ego.speed), dt)
            )
        # A tuple, not an array: merge's and roundabout's rewards test ``action in [0, 2]``, which an
        # array cannot answer. ContinuousAction clips and maps it all the same.
        _, _, terminated, _, _ = env.step(tuple(float(value) for value in action))
        if terminated and driving and not ego.crashed:
            # The env ends the episode for the ego's arrival; record the final state and stop.
            trace.record(env.road, ego)
            ended = "arrived"
            break
    env.close()

    metrics = episode_metrics(
        trace.trace(dt),
        seed=seed,
        plans=len(planning.records) if planning else 0,
        planner_failures=planning.failures if planning else 0,
        plan_latencies=planning.latencies if planning else (),
    )
    return EpisodeResult(
        metrics=metrics, ended=ended, steps=planning.records if planning else expert_records, film=film
    )
