"""A human-like ego in highway-env: an IDM/MOBIL driver in the controlled vehicle's place.

highway-env's controlled vehicle (an ``MDPVehicle``) waits for an agent's actions. To log a
*human* driving, :func:`build_scene` swaps it for a :class:`HumanDriver` (highway-env's
``IDMVehicle``: IDM keeps the distance, MOBIL changes lanes, and the intersection's regulated road
makes it yield), both in ``road.vehicles`` and as the env's controlled vehicle. ``IDMVehicle.act``
ignores the action it is given, so stepping the env with any action lets the ego drive itself while
the env runs its own traffic (spawning and clearing vehicles at the intersection).

The traffic is made denser and more varied than highway-env's defaults: target speeds are spread so
that vehicles overtake, brake and merge, the highway ego starts inside the platoon rather than
behind it, and the merge has several vehicles on the ramp.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from gptdriver.errors import GptDriverError
from gptdriver.sources.highway.config import SAMPLE_HZ, SimulationConfig


class HumanDriver(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle with its published parameters pinned.

    The intersection env overwrites IDM class attributes of its traffic class on every reset; a
    class of our own keeps those edits away from ``IDMVehicle`` and from the other environments.
    """

    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    # Accept a tighter gap than highway-env's 2 m/s^2 for the new follower, as people do in dense
    # traffic; with the default, lane changes all but stop once the road is busy.
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 3.0

    def step(self, dt: float) -> None:
        # IDM brakes through zero when a gap closes suddenly (a merge, a roundabout entry) and
        # would then reverse; a driver stops instead.
        if not self.crashed and self.speed + self.action["acceleration"] * dt < 0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)


class Truck(HumanDriver):
    """A slow, long IDM/MOBIL vehicle; cars overtake it. Its category is ``truck``."""

    LENGTH = 10.0
    WIDTH = 2.5


class IntersectionDriver(HumanDriver):
    """The intersection's traffic and ego class; the env sets its jam distance and comfort limits."""


# Exits from the ego's entry and the turn each one is, per environment with a choice of route.
# highway-env draws its y axis downwards, so its "right" is the driver's right on screen and after
# the flip to a y-up world alike.
INTERSECTION_EXITS = {"o3": "right", "o2": "straight", "o1": "left"}
ROUNDABOUT_EXITS = {"exr": "first exit (right)", "nxr": "straight", "wxr": "third exit (left)"}

TRUCK_SHARE = 0.4  # of the highway's right-lane traffic
# The highway ego is keener to overtake than the traffic (highway-env's MOBIL threshold is 0.2).
EGO_LANE_CHANGE_MIN_ACC_GAIN = 0.05  # m/s^2

_TRAFFIC_CLASS_PATH = {"intersection": f"{__name__}.IntersectionDriver"}
_DEFAULT_TRAFFIC_CLASS_PATH = f"{__name__}.HumanDriver"


def env_config(config: SimulationConfig, destination: str | None = None) -> dict:
    """The highway-env configuration for a resolved :class:`SimulationConfig`."""
    settings = {
        # A cheap observation: nothing reads the env's observations, frames come from the vehicles.
        "observation": {"type": "AttributesObservation", "attributes": ["time"]},
        "simulation_frequency": config.simulation_frequency,
        "policy_frequency": SAMPLE_HZ,  # one env step per 0.5 s sample
        "duration": config.duration,
        "other_vehicles_type": _TRAFFIC_CLASS_PATH.get(config.env, _DEFAULT_TRAFFIC_CLASS_PATH),
        "offscreen_rendering": True,
    }
    if config.env == "highway":
        settings.update(
            lanes_count=config.lanes,
            vehicles_count=config.vehicles_count,
            vehicles_density=config.vehicles_density,
        )
    elif config.env == "merge":
        settings.update(lanes_count=config.lanes, vehicles_count=config.vehicles_count)
    elif config.env == "roundabout":
        settings.update(roundabout_lanes=config.lanes, vehicles_count=config.vehicles_count)
    elif config.env == "intersection":
        settings.update(
            initial_vehicle_count=config.vehicles_count,
            spawn_probability=min(1.0, 0.6 * config.vehicles_density),
            destination=destination,
        )
    return settings


def _replace_vehicle(road, old: Vehicle, new: Vehicle) -> None:
    road.vehicles[road.vehicles.index(old)] = new


def _spread_target_speeds(vehicles, rng: np.random.Generator, low: float, high: float) -> None:
    """Give each vehicle its own desired speed, so traffic overtakes and brakes."""
    for vehicle in vehicles:
        vehicle.target_speed = float(rng.uniform(low, high))


def _keep_right_speeds(vehicles, rng: np.random.Generator, lanes: int) -> None:
    """Desired speeds that rise from the right lane (about 20 m/s) to the left one (about 28 m/s),
    as on a real highway: lanes differ, so MOBIL finds gains in changing lane."""
    for vehicle in vehicles:
        leftness = 1.0 - vehicle.lane_index[2] / max(lanes - 1, 1)  # lane 0 is the leftmost
        vehicle.target_speed = float(20.0 + 8.0 * leftness + rng.uniform(-2.0, 2.0))


def _make_trucks(road, ego: Vehicle, rng: np.random.Generator, lanes: int) -> None:
    """Turn a share of the right-lane traffic into slow trucks, which the others overtake."""
    for vehicle in list(road.vehicles):
        if vehicle is not ego and vehicle.lane_index[2] == lanes - 1 and rng.random() < TRUCK_SHARE:
            truck = Truck.create_from(vehicle)
            truck.target_speed = float(rng.uniform(16.0, 22.0))
            _replace_vehicle(road, vehicle, truck)


def _add_ramp_vehicles(env, rng: np.random.Generator, count: int) -> None:
    """Vehicles on the merge's access ramp, spaced at least 15 m apart, that must merge in."""
    road = env.road
    ramp = road.network.get_lane(("j", "k", 0))
    # Keep clear of the merging vehicle highway-env already placed on the ramp.
    placed = [ramp.local_coordinates(v.position)[0] for v in road.vehicles if v.lane_index[:2] == ("j", "k")]
    added = 0
    for _ in range(10 * count):
        if added == count:
            break
        longitudinal = float(rng.uniform(10.0, ramp.length - 10.0))
        if all(abs(longitudinal - other) > 15.0 for other in placed):
            position, heading = ramp.position(longitudinal, 0.0), ramp.heading_at(longitudinal)
            vehicle = HumanDriver(road, position, heading, speed=float(rng.uniform(18.0, 24.0)))
            vehicle.target_speed = float(rng.uniform(26.0, 30.0))
            road.vehicles.append(vehicle)
            placed.append(longitudinal)
            added += 1


def build_scene(config: SimulationConfig, scene_seed: int, destination: str | None = None):
    """Reset a headless env for one scene and put a human driver in control.

    ``destination`` is the exit node the ego drives to (intersection: a key of
    :data:`INTERSECTION_EXITS`, roundabout: of :data:`ROUNDABOUT_EXITS`); None draws one from the
    scene seed. Returns ``(env, ego, route)``: the unwrapped env, the ego vehicle, and the chosen
    route's name (``None`` where the environment has no choice of route).
    """
    rng = np.random.default_rng(scene_seed)
    exits = {"intersection": INTERSECTION_EXITS, "roundabout": ROUNDABOUT_EXITS}.get(config.env)
    drawn = str(rng.choice(list(exits))) if exits else None  # drawn even when overridden: same traffic
    if destination is not None and (exits is None or destination not in exits):
        raise GptDriverError(f"{config.env} has no exit {destination!r}; choose from {sorted(exits or [])}")
    destination = destination or drawn
    with warnings.catch_warnings():
        # gymnasium flags the v0 ids as out of date (see ENV_DEFAULTS for why the intersection keeps one).
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make(config.gym_id, config=env_config(config, destination), render_mode=None).unwrapped
    env.reset(seed=int(scene_seed % 2**31))
    road = env.road
    controlled = env.vehicle
    traffic_class = IntersectionDriver if config.env == "intersection" else HumanDriver

    if config.env == "highway":
        # highway-env lines the traffic up ahead of the controlled vehicle; drive one from inside
        # the platoon instead, and let the controlled vehicle become traffic.
        _replace_vehicle(road, controlled, traffic_class.create_from(controlled))
        others = sorted(road.vehicles, key=lambda v: v.position[0])
        chosen = others[int(rng.integers(len(others) // 4, len(others) // 2 + 1))]
        ego = traffic_class.create_from(chosen)
        _replace_vehicle(road, chosen, ego)
        _keep_right_speeds([v for v in road.vehicles if v is not ego], rng, config.lanes)
        _make_trucks(road, ego, rng, config.lanes)
        ego.target_speed = float(rng.uniform(26.0, 30.0))
        ego.LANE_CHANGE_MIN_ACC_GAIN = EGO_LANE_CHANGE_MIN_ACC_GAIN
        # As in highway-env's fast highway: only collisions that involve the ego are checked, which
        # saves a third of the time; IDM traffic on a straight road hardly ever collides.
        for vehicle in road.vehicles:
            vehicle.check_collisions = vehicle is ego
    else:
        ego = traffic_class.create_from(controlled)
        _replace_vehicle(road, controlled, ego)
        if config.env == "merge":
            _spread_target_speeds([v for v in road.vehicles if v is not ego], rng, 20.0, 30.0)
            ego.target_speed = float(rng.uniform(24.0, 30.0))
            _add_ramp_vehicles(env, rng, max(2, config.vehicles_count // 6))
        elif config.env == "roundabout":
            ego.plan_route_to(destination)
    env.controlled_vehicles = [ego]
    return env, ego, exits[destination] if exits else None


def leaving_map(vehicle: Vehicle, margin_s: float = 1.0) -> bool:
    """True once the vehicle is about to drive off the end of the map.

    That is: within ``margin_s`` seconds (at its speed, and at least one vehicle length) of the end
    of a lane that leads nowhere, or that is the last lane of its planned route (the intersection's
    exits link back to its entries, so the graph alone does not end there).
    """
    lane: AbstractLane = vehicle.lane
    longitudinal, _ = lane.local_coordinates(vehicle.position)
    margin = max(vehicle.LENGTH, vehicle.speed * margin_s)
    if lane.length - longitudinal > margin:
        return False
    _from, _to, _ = vehicle.lane_index
    network = vehicle.road.network
    if not network.graph.get(_to):
        return True
    route = getattr(vehicle, "route", None)
    return bool(route) and tuple(route[-1][:2]) == (_from, _to)


def route_command(vehicle: ControlledVehicle, horizon_s: float = 3.0):
    """The mission command a navigation system would give now, from the vehicle's planned route.

    The point reached along the route after ``horizon_s`` seconds at the current speed (at least
    one vehicle length ahead), in the vehicle's frame, gives the command as
    :func:`~gptdriver.frames.geometry.command_from_future` does for a logged future. Without a
    route (the highway), the road ahead is followed. For closed-loop observations, where no future
    is logged yet.
    """
    from gptdriver.frames.geometry import command_from_future, world_to_ego, y_down_to_y_up

    network = vehicle.road.network
    route = list(getattr(vehicle, "route", None) or [])
    if not route or tuple(route[0][:2]) != tuple(vehicle.lane_index[:2]):
        route = [vehicle.lane_index] + route
    # highway-env keeps the current lane id on roads whose lane id the route leaves open, even where
    # the road has fewer lanes (a roundabout exit); name the nearest existing lane instead.
    current_lane = vehicle.lane_index[2]
    route = [
        (start, end, lane if lane is not None else min(current_lane, len(network.graph[start][end]) - 1))
        for start, end, lane in route
    ]
    longitudinal, _ = vehicle.lane.local_coordinates(vehicle.position)
    ahead = max(vehicle.LENGTH, vehicle.speed * horizon_s)
    point, _ = network.position_heading_along_route(route, longitudinal + ahead, 0.0, vehicle.lane_index)
    position, heading = y_down_to_y_up(np.array([vehicle.position, point]), vehicle.heading)
    return command_from_future(world_to_ego(position[1:], position[0], float(heading)))
