"""Planners by name, as highway-env registers environments: ``make_planner("ego-mlp", seed=1)``.

Each name maps to an entry point ``"module:attribute"`` that is imported only when the planner is
made, so listing names never imports torch. A saved planner is a directory whose ``config.json``
names its planner; :func:`load_planner` reads that name and hands the directory to the planner's
loader (the class's ``from_pretrained``, or the function registered for it).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from gptdriver import safejson
from gptdriver.errors import GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.io import write_json_atomically
from gptdriver.planners.base import Planner

CONFIG_FILE = "config.json"


def _resolve(entry_point: str):
    """The attribute that ``"module:attribute"`` names, its module imported now."""
    module_name, _, attribute = entry_point.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


@dataclass(frozen=True)
class PlannerSpec:
    """A registered planner: where its class lives, whether it learns, whether it is a baseline,
    whether its training runs in seeded epochs (it then takes ``seed`` and ``max_epochs``), and how
    a saved directory is loaded: ``loader`` (``"module:function"`` of the directory) or, without
    one, the class's ``from_pretrained``."""

    name: str
    entry_point: str
    trainable: bool = False
    baseline: bool = False
    epochs: bool = False
    loader: str | None = None

    def load_class(self) -> type[Planner]:
        return _resolve(self.entry_point)

    def load_saved(self, directory: str | Path) -> Planner:
        """The planner saved in ``directory``."""
        if self.loader is not None:
            return _resolve(self.loader)(directory)
        planner_class = self.load_class()
        if not hasattr(planner_class, "from_pretrained"):
            raise GptDriverError(f"{directory}: planner {self.name!r} cannot be loaded from a directory")
        return planner_class.from_pretrained(directory)


_REGISTRY: dict[str, PlannerSpec] = {}


def register_planner(
    name: str,
    entry_point: str,
    *,
    trainable: bool = False,
    baseline: bool = False,
    epochs: bool | None = None,
    loader: str | None = None,
) -> None:
    """Register a planner class under ``name``; registering a name twice is a bug. ``epochs``
    defaults to ``trainable``: a learner that trains otherwise (a memory) says ``epochs=False``.
    ``loader`` names the function that loads a saved directory, where the class has no
    ``from_pretrained`` of its own."""
    if name in _REGISTRY and _REGISTRY[name].entry_point != entry_point:
        raise ValueError(f"planner {name!r} is already registered as {_REGISTRY[name].entry_point}")
    epochs = trainable if epochs is None else epochs
    _REGISTRY[name] = PlannerSpec(
        name, entry_point, trainable=trainable, baseline=baseline, epochs=epochs, loader=loader
    )


def planner_spec(name: str) -> PlannerSpec:
    """The registration of ``name``; an unknown name is the user's error and lists the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise GptDriverError(f"unknown planner {name!r}; known: {', '.join(planner_names())}") from None


def planner_names() -> list[str]:
    """Every registered planner, in registration order."""
    return list(_REGISTRY)


def baseline_names() -> list[str]:
    """The ego-status baselines every comparison includes, analytic ones first."""
    return [name for name, spec in _REGISTRY.items() if spec.baseline]


def make_planner(name: str, **kwargs) -> Planner:
    """A new planner of the registered ``name``; ``kwargs`` go to its constructor."""
    return planner_spec(name).load_class()(**kwargs)


def fit_baseline(
    name: str,
    frames: Sequence[Frame],
    *,
    seed: int = 0,
    max_epochs: int | None = None,
    progress: bool = False,
    settings: dict | None = None,
) -> Planner:
    """A baseline ready to plan: analytic ones as they are, learned ones trained on ``frames``.

    Every caller (CLI, demo, experiments) trains the baselines this one way, so they compare alike.
    ``settings`` go to the planner's constructor beside the seed and epochs (e.g. the memory's k).
    """
    spec = planner_spec(name)
    if not spec.baseline:
        raise GptDriverError(f"{name!r} is not a baseline; baselines: {', '.join(baseline_names())}")
    settings = dict(settings or {})
    if not spec.trainable:
        return make_planner(name, **settings)
    if not frames:
        raise GptDriverError(f"{name} needs training frames, and the training split is empty")
    if spec.epochs:
        settings["seed"] = seed
        if max_epochs is not None:
            settings["max_epochs"] = max_epochs
    return make_planner(name, **settings).fit(frames, progress=progress)


def read_saved_config(
    directory: str | Path, *, what: str = "model directory", made_by: str = "a saved planner"
) -> dict:
    """The ``config.json`` of a saved planner directory, checked to name a planner: the one reader
    of that format (a language-model run is read here too). ``what`` and ``made_by`` word the errors."""
    directory = Path(directory)
    if not directory.is_dir():
        raise GptDriverError(f"{directory}: no such {what}")
    path = directory / CONFIG_FILE
    if not path.exists():
        raise GptDriverError(f"{directory}: no {CONFIG_FILE}; not {made_by}, or its save did not finish")
    config = safejson.read(path, "planner config")
    if not isinstance(config, dict) or not isinstance(config.get("planner"), str):
        raise GptDriverError(f"{path}: no 'planner' name; not a saved gptdriver planner")
    return config


def write_saved_config(directory: Path, saved: dict) -> None:
    """Write a saved planner's ``config.json``, last and atomically: a directory whose save was
    interrupted has none (or an old one next to weights of the same shape). OSError propagates."""
    write_json_atomically(directory / CONFIG_FILE, saved)


def saved_settings(directory: str | Path, planner: str) -> tuple[dict, dict]:
    """The ``config.json`` of a directory saved by ``planner``, and its ``config`` settings."""
    directory = Path(directory)
    saved = read_saved_config(directory)
    if saved["planner"] != planner:
        raise GptDriverError(f"{directory} holds a {saved['planner']!r} planner, not {planner!r}")
    settings = saved.get("config")
    if not isinstance(settings, dict):
        raise GptDriverError(f"{directory / CONFIG_FILE}: no 'config' settings")
    return saved, settings


def load_planner(directory: str | Path) -> Planner:
    """Load a saved planner (``save_pretrained``, or a language-model run), whichever registered kind it is."""
    return planner_spec(read_saved_config(directory)["planner"]).load_saved(directory)


register_planner("constant-velocity", "gptdriver.planners.baselines:ConstantVelocityPlanner", baseline=True)
register_planner("constant-acceleration", "gptdriver.planners.baselines:ConstantAccelerationPlanner", baseline=True)
register_planner("lane-velocity", "gptdriver.planners.baselines:LaneVelocityPlanner", baseline=True)
register_planner("ego-mlp", "gptdriver.planners.mlp:EgoMLPPlanner", trainable=True, baseline=True)
register_planner("object-mlp", "gptdriver.planners.mlp:ObjectMLPPlanner", trainable=True, baseline=True)
register_planner("context-mlp", "gptdriver.planners.mlp:ContextMLPPlanner", trainable=True, baseline=True)
register_planner("memory", "gptdriver.planners.memory:MemoryPlanner", trainable=True, baseline=True, epochs=False)
register_planner(
    "language-model",
    "gptdriver.planners.lm.planner:LanguageModelPlanner",
    trainable=True,
    loader="gptdriver.planners.spec:load_language_planner",
)
