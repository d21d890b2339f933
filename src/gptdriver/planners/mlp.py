"""Learned ego-status baselines: small MLPs from features to 6 waypoints, after AD-MLP.

* ``ego-mlp``: ego history, ego state and the one-hot command (:func:`~.features.ego_features`).
* ``object-mlp``: the same plus the K nearest objects with their predicted futures
  (:func:`~.features.object_features`).
* ``context-mlp``: the object MLP plus the map's route (:func:`~.features.route_features`: the
  lane-following rollout and the nearest lanes' offsets), joined to the ego features. It plans a
  correction to the lane-following rollout (the constant-velocity one where a frame has no route),
  so what it learns starts from PDM's prior rather than from nothing. One small encoder, shared by
  all K objects, reads each
  present object; their max-pool joins the ego features (a Deep Sets / PointNet-style set input).
  Sharing the weights is what lets it learn from little data: the flat concatenation of K object
  slots it replaced had K times the input weights, and on the few frames of ``demo --quick`` its
  early stopping kept an untrained epoch (docs/results.md).

Both output (6, 2) waypoints in the ego frame (x right, y forward, metres) at 0.5 s .. 3 s. They
train in seconds on a CPU: Adam on an L1 (default) or L2 loss in metres over the logged waypoints,
with early stopping on the planner's L2 error over a held-out share of the training scenes.
Training is deterministic for a seed. Feature and target normalisation live in the network as
buffers, so a saved model (``config.json`` + ``model.safetensors``, as in Hugging Face's
``save_pretrained``) needs nothing else to plan.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, ValidationError
from torch import nn

from gptdriver import __version__
from gptdriver.dataset.splits import assign_splits
from gptdriver.errors import GptDriverError, invalid_settings
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_STEPS, Frame, Observation
from gptdriver.io import atomic_output
from gptdriver.planners.base import Planner
from gptdriver.planners.baselines import timed_plans
from gptdriver.planners.features import (
    EGO_FEATURES,
    OBJECT_FEATURES,
    ROUTE_FEATURES,
    ego_features,
    object_features,
    route_features,
)
from gptdriver.planners.registry import CONFIG_FILE, saved_settings, write_saved_config

WEIGHTS_FILE = "model.safetensors"
FORMAT_VERSION = 2  # 2: the object MLP reads objects through a shared encoder


class MLPConfig(BaseModel):
    """Architecture and training settings of an MLP baseline (saved in ``config.json``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    num_objects: int = Field(0, ge=0, description="K nearest objects in the input; 0 for ego-mlp")
    route: bool = Field(False, description="the map's route features in the input (context-mlp)")
    hidden_sizes: tuple[PositiveInt, ...] = (256, 256)
    object_width: PositiveInt = Field(64, description="object-mlp: width of the per-object encoder and its pool")
    dropout: float = Field(0.0, ge=0, lt=1, description="dropout after each hidden layer while training")
    loss: Literal["l1", "l2"] = Field("l1", description="l1: mean |error| per coordinate; l2: mean squared error")
    learning_rate: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    batch_size: PositiveInt = 128
    max_epochs: PositiveInt = 200
    patience: PositiveInt = Field(20, description="stop after this many epochs without a better held-out L2")
    held_out_fraction: float = Field(0.1, gt=0, lt=1, description="share of training scenes held out")
    seed: int = 0

    @property
    def context_dim(self) -> int:
        """Features before the object rows: the ego's, then the route's where asked for."""
        return EGO_FEATURES + (ROUTE_FEATURES if self.route else 0)

    @property
    def input_dim(self) -> int:
        return self.context_dim + self.num_objects * OBJECT_FEATURES


class TrainingSummary(BaseModel):
    """How a fit went. Losses are those of ``MLPConfig.loss`` in metres (squared for l2)."""

    train_frames: int
    held_out_frames: int
    epochs: int
    best_epoch: int
    train_loss: float
    held_out_loss: float
    held_out_l2_m: float = Field(description="mean waypoint displacement on the held-out frames, metres")
    seconds: float


class WaypointMLP(nn.Module):
    """Raw features (B, input_dim) -> waypoints (B, 6, 2) in metres, normalisation included.

    The input is ``context_dim`` features (``ego_features``, then ``route_features`` where the
    planner reads the route) followed by ``num_objects`` rows of ``object_features`` (flattened).
    The context goes to the waypoint layers as it is. With ``residual`` the output is added to the
    rollout that opens the route features (raw, metres), so the network learns a correction to it.
    Each object row goes through one shared encoder (two ReLU layers of
    ``object_width``); the encodings of the present objects are max-pooled, so the pool does not
    depend on the order or number of objects, and joined to the ego features for the waypoint
    layers. Absent rows pool as zeros, the ReLU's floor.
    """

    def __init__(
        self,
        input_dim: int,
        hidden_sizes: Sequence[int],
        dropout: float = 0.0,
        num_objects: int = 0,
        object_width: int = 64,
        context_dim: int = EGO_FEATURES,
        residual: bool = False,
    ):
        super().__init__()
        if input_dim != context_dim + num_objects * OBJECT_FEATURES:
            raise ValueError(
                f"input_dim {input_dim} does not hold {context_dim} context features and {num_objects} objects"
            )
        if residual and context_dim < EGO_FEATURES + ROUTE_FEATURES:
            raise ValueError("a residual network needs the route features")
        self.num_objects = num_objects
        self.context_dim = context_dim
        self.residual = residual
        self.objects = (
            nn.Sequential(
                nn.Linear(OBJECT_FEATURES, object_width), nn.ReLU(), nn.Linear(object_width, object_width), nn.ReLU()
            )
            if num_objects
            else None
        )
        layers: list[nn.Module] = []
        width = context_dim + (object_width if num_objects else 0)
        for hidden in hidden_sizes:
            # Dropout always sits in the stack (p = 0 is the identity) so weight names never depend on it.
            layers += [nn.Linear(width, hidden), nn.ReLU(), nn.Dropout(dropout)]
            width = hidden
        layers.append(nn.Linear(width, 2 * FUTURE_STEPS))
        self.layers = nn.Sequential(*layers)
        self.register_buffer("feature_mean", torch.zeros(input_dim))
        self.register_buffer("feature_std", torch.ones(input_dim))
        self.register_buffer("target_mean", torch.zeros(2 * FUTURE_STEPS))
        self.register_buffer("target_std", torch.ones(2 * FUTURE_STEPS))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        normalised = (features - self.feature_mean) / self.feature_std
        inputs = normalised[:, : self.context_dim]
        if self.objects is not None:
            rows = normalised[:, self.context_dim :].view(-1, self.num_objects, OBJECT_FEATURES)
            present = features[:, self.context_dim :].view(-1, self.num_objects, OBJECT_FEATURES)[..., -1:] > 0.5
            pooled = (self.objects(rows) * present).amax(dim=1)  # (B, object_width)
            inputs = torch.cat([inputs, pooled], dim=1)
        waypoints = (self.layers(inputs) * self.target_std + self.target_mean).view(-1, FUTURE_STEPS, 2)
        return waypoints + self.base(features) if self.residual else waypoints

    def base(self, features: torch.Tensor) -> torch.Tensor:
        """(B, 6, 2) the rollout a residual network corrects: the first 12 route features, raw."""
        return features[:, EGO_FEATURES : EGO_FEATURES + 2 * FUTURE_STEPS].view(-1, FUTURE_STEPS, 2)


class MLPPlanner(Planner):
    """Shared machinery of the MLP baselines; use :class:`EgoMLPPlanner` or :class:`ObjectMLPPlanner`."""

    default_objects = 0
    default_route = False

    def __init__(self, **settings):
        try:
            self.config = MLPConfig(**{"num_objects": self.default_objects, "route": self.default_route, **settings})
        except ValidationError as exc:
            raise invalid_settings(self.name, exc) from None
        self._check_objects(self.config.num_objects)
        self.network: WaypointMLP | None = None
        self.training: TrainingSummary | None = None

    def _check_objects(self, num_objects: int) -> None:
        raise NotImplementedError

    # -- features ----------------------------------------------------------------------------

    def features(self, observations: Sequence[Observation]) -> np.ndarray:
        """(N, input_dim) float32 network input."""
        blocks = [ego_features(observations)]
        if self.config.route:
            blocks.append(route_features(observations))
        if self.config.num_objects:
            blocks.append(object_features(observations, self.config.num_objects).reshape(len(observations), -1))
        return np.concatenate(blocks, axis=1)

    # -- planning ----------------------------------------------------------------------------

    def plan(self, observations: Sequence[Observation]) -> list[Plan]:
        network = self._trained_network()
        started = time.perf_counter()
        with torch.inference_mode():
            waypoints = network(torch.from_numpy(self.features(observations))).double().numpy()
        return timed_plans(observations, waypoints, started)

    def _new_network(self) -> WaypointMLP:
        config = self.config
        return WaypointMLP(
            config.input_dim,
            config.hidden_sizes,
            config.dropout,
            config.num_objects,
            config.object_width,
            config.context_dim,
            residual=config.route,
        )

    def _trained_network(self) -> WaypointMLP:
        if self.network is None:
            raise GptDriverError(f"{self.name} is not trained: call fit(frames) or load it with from_pretrained(dir)")
        return self.network

    # -- training ----------------------------------------------------------------------------

    def fit(self, frames: Sequence[Frame], progress: bool = False) -> MLPPlanner:
        """Train on frames with a logged future; ``progress`` shows a rich progress bar."""
        started = time.perf_counter()
        config = self.config
        frames = [f for f in frames if f.truth.future_mask.any()]
        if len(frames) < 2:
            raise GptDriverError(
                f"{self.name}: need at least 2 training frames with a logged future, got {len(frames)}"
            )
        held_out = held_out_mask(frames, config.held_out_fraction, config.seed)
        features = torch.from_numpy(self.features(self.observations(frames)))
        targets = torch.from_numpy(np.array([f.truth.future for f in frames], dtype=np.float32))  # (N, 6, 2)
        masks = torch.from_numpy(np.array([f.truth.future_mask for f in frames], dtype=np.float32))  # (N, 6)
        train, held = torch.from_numpy(~held_out), torch.from_numpy(held_out)

        with seeded_torch(config.seed):
            network = self._new_network()
            fit_normalisation(network, features[train], targets[train], masks[train])
            optimizer = torch.optim.AdamW(
                network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
            )
            order = torch.Generator().manual_seed(config.seed)
            train_idx = torch.nonzero(train).squeeze(1)
            best_l2, best_epoch, best_state, best_losses = float("inf"), 0, None, (0.0, 0.0)
            with _progress_bar(progress, self.name, config.max_epochs) as advance:
                for epoch in range(1, config.max_epochs + 1):
                    network.train()
                    train_loss = 0.0
                    for batch in train_idx[torch.randperm(len(train_idx), generator=order)].split(config.batch_size):
                        loss = waypoint_loss(network(features[batch]), targets[batch], masks[batch], config.loss)
                        optimizer.zero_grad()
                        loss.backward()
                        optimizer.step()
                        train_loss += loss.item() * len(batch)
                    train_loss /= len(train_idx)
                    network.eval()
                    with torch.no_grad():
                        predicted = network(features[held])
                        held_loss = waypoint_loss(predicted, targets[held], masks[held], config.loss).item()
                        held_l2 = mean_displacement(predicted, targets[held], masks[held]).item()
                    if held_l2 < best_l2:
                        best_l2, best_epoch, best_losses = held_l2, epoch, (train_loss, held_loss)
                        best_state = copy.deepcopy(network.state_dict())
                    advance(epoch, train_loss, held_loss, held_l2)
                    if epoch - best_epoch >= config.patience:
                        break
            network.load_state_dict(best_state)
        network.eval()
        self.network = network
        self.training = TrainingSummary(
            train_frames=int(train.sum()),
            held_out_frames=int(held.sum()),
            epochs=epoch,
            best_epoch=best_epoch,
            train_loss=best_losses[0],
            held_out_loss=best_losses[1],
            held_out_l2_m=best_l2,
            seconds=time.perf_counter() - started,
        )
        return self

    # -- saving and loading ------------------------------------------------------------------

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory`` (created if needed)."""
        from safetensors.torch import save_file

        network = self._trained_network()
        directory = Path(directory)
        try:
            directory.mkdir(parents=True, exist_ok=True)
            weights = directory / WEIGHTS_FILE
            with atomic_output(weights) as partial:
                save_file({k: v.detach().contiguous() for k, v in network.state_dict().items()}, str(partial))
            saved = {
                "planner": self.name,
                "format_version": FORMAT_VERSION,
                "gptdriver_version": __version__,
                "input_dim": self.config.input_dim,
                "config": self.config.model_dump(mode="json"),
                "training": self.training.model_dump() if self.training else None,
            }
            write_saved_config(directory, saved)
        except OSError as exc:
            raise GptDriverError(f"cannot save {self.name} to {directory}: {exc.strerror or exc}") from None
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> MLPPlanner:
        """Load a planner saved with :meth:`save_pretrained`; a bad directory is a GptDriverError."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        directory = Path(directory)
        saved, settings = saved_settings(directory, cls.name)
        if saved.get("format_version") != FORMAT_VERSION:
            raise GptDriverError(
                f"{directory / CONFIG_FILE}: format version {saved.get('format_version')!r}, "
                f"this gptdriver reads {FORMAT_VERSION}"
            )
        try:
            planner = cls(**settings)
        except GptDriverError as exc:
            raise GptDriverError(f"{directory / CONFIG_FILE}: {exc}") from None
        if saved.get("input_dim") != planner.config.input_dim:
            raise GptDriverError(
                f"{directory / CONFIG_FILE}: input_dim {saved.get('input_dim')!r} does not match this gptdriver's "
                f"features ({planner.config.input_dim}); retrain the model"
            )
        try:
            planner.training = TrainingSummary(**saved["training"]) if saved.get("training") else None
        except (TypeError, ValidationError):
            raise GptDriverError(f"{directory / CONFIG_FILE}: corrupt 'training' summary") from None
        weights = directory / WEIGHTS_FILE
        if not weights.is_file():
            raise GptDriverError(f"{directory}: no {WEIGHTS_FILE}")
        try:
            tensors = load_file(weights)
        except (SafetensorError, OSError, ValueError) as exc:
            raise GptDriverError(f"{weights}: unreadable or corrupt safetensors ({exc})") from None
        network = planner._new_network()
        try:
            network.load_state_dict(tensors, strict=True)
        except RuntimeError as exc:
            first_line = str(exc).strip().splitlines()[-1].strip()
            raise GptDriverError(f"{weights}: weights do not match {CONFIG_FILE} ({first_line})") from None
        network.eval()
        planner.network = network
        return planner


class EgoMLPPlanner(MLPPlanner):
    """AD-MLP style: ego history, ego state and command in, 6 waypoints out."""

    name = "ego-mlp"
    default_objects = 0

    def _check_objects(self, num_objects: int) -> None:
        if num_objects != 0:
            raise GptDriverError(f"{self.name} sees no objects (num_objects must be 0); use object-mlp")
        if self.config.route:
            raise GptDriverError(f"{self.name} reads no map (route must be false); use context-mlp")


class ObjectMLPPlanner(MLPPlanner):
    """Ego status plus the K nearest objects (default 8) and their predicted futures."""

    name = "object-mlp"
    default_objects = 8

    def _check_objects(self, num_objects: int) -> None:
        if num_objects < 1:
            raise GptDriverError(f"{self.name} needs num_objects >= 1 (for none, use ego-mlp)")
        if self.config.route != self.default_route:
            raise GptDriverError(
                f"{self.name} {'reads' if self.default_route else 'reads no'} map: "
                f"route must be {str(self.default_route).lower()}"
            )


class ContextMLPPlanner(ObjectMLPPlanner):
    """The object MLP plus the map's route: the lane-following rollout and the nearest lanes'
    offsets. Frames without a map read zeros with the route's presence flag off."""

    name = "context-mlp"
    default_route = True


# -- training helpers --------------------------------------------------------------------------


def held_out_mask(frames: Sequence[Frame], fraction: float, seed: int) -> np.ndarray:
    """(N,) bool, True for frames held out for early stopping: whole scenes where there are two
    or more (so neighbouring frames of one scene never sit on both sides), else single frames."""
    scenes = [f.scene_id for f in frames]
    if len(set(scenes)) >= 2:
        held_scenes = set(assign_splits(scenes, val_fraction=fraction, seed=seed)["val"])
        return np.array([scene in held_scenes for scene in scenes])
    count = min(max(1, round(fraction * len(frames))), len(frames) - 1)
    mask = np.zeros(len(frames), dtype=bool)
    mask[np.random.default_rng(seed).permutation(len(frames))[:count]] = True
    return mask


def fit_normalisation(network: WaypointMLP, features: torch.Tensor, targets: torch.Tensor, masks: torch.Tensor) -> None:
    """Standardise inputs and outputs (for a residual network, the corrections) with training
    statistics; constant inputs keep scale 1.

    Object rows share one set of statistics, taken over the present objects only, because one
    encoder reads every row (zero padding would drag the mean of a sparse slot to zero)."""
    mean, std = features.mean(dim=0), features.std(dim=0, unbiased=False)
    if network.num_objects:
        start = network.context_dim
        rows = features[:, start:].reshape(-1, OBJECT_FEATURES)
        present = rows[rows[:, -1] > 0.5]
        if len(present):
            mean[start:] = present.mean(dim=0).repeat(network.num_objects)
            std[start:] = present.std(dim=0, unbiased=False).repeat(network.num_objects)
    network.feature_mean.copy_(mean)
    network.feature_std.copy_(_unit_where_constant(std))
    if network.residual:  # the network's own output is the correction to the rollout
        targets = targets - network.base(features)
    weights = masks[:, :, None].expand_as(targets).reshape(len(targets), -1)  # (N, 12)
    flat = targets.reshape(len(targets), -1)
    count = weights.sum(dim=0).clamp(min=1.0)
    target_mean = (flat * weights).sum(dim=0) / count
    target_std = (((flat - target_mean) ** 2 * weights).sum(dim=0) / count).sqrt()
    network.target_mean.copy_(target_mean)
    network.target_std.copy_(_unit_where_constant(target_std))


def _unit_where_constant(std: torch.Tensor) -> torch.Tensor:
    return torch.where(std > 1e-6, std, torch.ones_like(std))


def waypoint_loss(predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, kind: str) -> torch.Tensor:
    """Mean over logged waypoints of the summed per-coordinate |error| (l1) or squared error (l2)."""
    error = predicted - target
    per_waypoint = error.abs().sum(-1) if kind == "l1" else error.pow(2).sum(-1)  # (N, 6)
    return (per_waypoint * mask).sum() / mask.sum().clamp(min=1.0)


def mean_displacement(predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance over logged waypoints, metres."""
    return ((predicted - target).norm(dim=-1) * mask).sum() / mask.sum().clamp(min=1.0)


@contextmanager
def seeded_torch(seed: int) -> Iterator[None]:
    """Seed torch, require deterministic kernels and use one CPU thread inside, leaving the
    caller's RNG, flags and thread count as they were.

    One thread because these networks are too small to gain from more, while several threads on a
    busy machine (parallel experiments, shared CI cores) slowed a fit down ten-fold in measurements.
    """
    deterministic = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(True)
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)
            torch.use_deterministic_algorithms(deterministic, warn_only=warn_only)


@contextmanager
def _progress_bar(enabled: bool, name: str, epochs: int):
    """A rich progress bar over epochs, or a no-op; yields ``advance(epoch, train, held, l2)``."""
    if not enabled:
        yield lambda *_: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[losses]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task(f"training {name}", total=epochs, losses="")

        def advance(epoch: int, train_loss: float, held_loss: float, held_l2: float) -> None:
            losses = f"train {train_loss:.3f}  held-out {held_loss:.3f}  L2 {held_l2:.2f} m"
            bar.update(task, completed=epoch, losses=losses)

        yield advance
