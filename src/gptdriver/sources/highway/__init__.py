"""highway-env as a data source: a human-like ego driving in dense simulated traffic.

The pieces, each reusable on its own:

* :mod:`~gptdriver.sources.highway.config`: :class:`SimulationConfig` and the per-environment
  defaults (highway, merge, roundabout, intersection).
* :mod:`~gptdriver.sources.highway.ego`: :func:`build_scene` resets a headless env and puts an
  IDM/MOBIL :class:`HumanDriver` in the controlled vehicle's place (it keeps its distance, changes
  lanes, yields, and follows a route to an exit chosen per scene); :func:`leaving_map` and
  :func:`route_command` for the live ego.
* :mod:`~gptdriver.sources.highway.recorder`: :class:`VehicleRecorder` snapshots every vehicle
  (position, heading, speed, velocity, steering, lane, crashed) into a :class:`VehicleLog`, one
  sample per 0.5 s, in a y-up world.
* :mod:`~gptdriver.sources.highway.convert`: :func:`observation_at` (history only) and
  :func:`frame_at` (plus 3 s of logged ground truth) turn a log sample into the ego frame.
* :mod:`~gptdriver.sources.highway.simulate`: :func:`simulate_dataset`, the ``gptdriver simulate``
  command: scenes in parallel processes, written atomically as a dataset.

Closed-loop driving reuses the same converter on a live episode (no future is needed)::

    from gptdriver.frames.object_prediction import make_prediction_model
    from gptdriver.sources.highway import VehicleRecorder, observation_at, route_command

    recorder = VehicleRecorder(scene_id="closed-loop-0", ego=env.vehicle)
    recorder.record(env.road, env.time)           # after reset and after every 0.5 s env step
    if len(recorder.log) > 4:                     # 2 s of history
        observation = observation_at(
            recorder.log, len(recorder.log) - 1,
            command=route_command(env.vehicle),
            prediction=make_prediction_model("constant-velocity"),
            rng=np.random.default_rng(0),
            source="highway-env:highway",
        )

Configure the env with ``policy_frequency=2`` so that one ``env.step`` is one sample.
"""

from gptdriver.sources.highway.config import ENV_DEFAULTS, ENVIRONMENTS, SimulationConfig
from gptdriver.sources.highway.convert import frame_at, frame_steps, frame_token, observation_at
from gptdriver.sources.highway.recorder import VehicleInfo, VehicleLog, VehicleRecorder, VehicleSample

__all__ = [
    "ENVIRONMENTS",
    "ENV_DEFAULTS",
    "SimulationConfig",
    "VehicleInfo",
    "VehicleLog",
    "VehicleRecorder",
    "VehicleSample",
    "build_scene",
    "frame_at",
    "frame_steps",
    "frame_token",
    "leaving_map",
    "observation_at",
    "route_command",
    "simulate_dataset",
]


def __getattr__(name: str):
    # The simulator-facing parts import highway-env; load them only when asked for.
    if name in ("build_scene", "leaving_map", "route_command", "HumanDriver"):
        from gptdriver.sources.highway import ego

        return getattr(ego, name)
    if name == "simulate_dataset":
        from gptdriver.sources.highway.simulate import simulate_dataset

        return simulate_dataset
    raise AttributeError(name)
