"""Plan a dataset split into a predictions file: the work of the ``plan`` and ``baseline`` commands.

The model is a spec (:mod:`gptdriver.planners.spec`). A local model decodes with a
:class:`~gptdriver.planners.lm.decoding.DecodingConfig`, in this process or, on a CPU with
enough batches, in a :class:`~gptdriver.planners.workers.PlannerPool` of processes that each hold
a copy; an ``openai:`` model answers through its API, with a ledger beside the predictions
(``OUT.ledger.jsonl``) so that a rerun never pays twice. The file is resumable either way
(:func:`~gptdriver.planners.planning.plan_to_file`). A baseline is made ready to plan by
:func:`ready_baseline`: loaded from where it was saved, or trained on the dataset's train split.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from gptdriver.errors import GptDriverError
from gptdriver.frames.plan import ReflectionCounts
from gptdriver.frames.types import Frame
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.planners.spec import ModelSpec, language_planner_loader, load_spec_planner


def ready_baseline(
    name: str,
    dataset,
    *,
    train_split: str = "train",
    load: Path | None = None,
    k: int | None = None,
    seed: int = 0,
    max_epochs: int | None = None,
):
    """The baseline ``name`` ready to plan: loaded from ``load`` (a directory it saved), else trained
    on ``dataset``'s ``train_split`` where it learns (analytic ones come as they are), with a
    progress bar. k: the memory baseline's neighbours (None: as saved, or 1)."""
    from gptdriver.planners.registry import fit_baseline, load_planner, planner_spec

    if k is not None and name != "memory":
        raise GptDriverError(f"--k is the memory baseline's; {name} takes no K")
    if load is not None:
        planner = load_planner(load)
        if planner.name != name:
            raise GptDriverError(f"{load} holds a {planner.name!r} model, not {name!r}")
        if k is not None:
            planner.config = planner.config.model_copy(update={"k": k})
        return planner
    trainable = planner_spec(name).trainable
    train_frames = dataset.split(train_split) if trainable else []
    if trainable and not train_frames:
        raise GptDriverError(
            f"{dataset.path}: training split {train_split!r} is empty; {name} has nothing to learn from"
        )
    settings = {} if k is None else {"k": k}
    return fit_baseline(name, train_frames, seed=seed, max_epochs=max_epochs, progress=True, settings=settings)


def planned_frames(data: str | Path, split: str, *, limit: int | None = None, sample: int | None = None) -> list[Frame]:
    """The frames of ``split`` to plan: the first ``limit``, or an even spread of ``sample``
    (the frames ``evaluate --sample`` scores), or all."""
    from gptdriver.dataset import even_spread, load_dataset

    if limit is not None and sample is not None:
        raise GptDriverError("choose --limit (the first N frames) or --sample (an even spread of N), not both")
    dataset = load_dataset(data)
    rows = dataset.rows(split)[:limit]
    if sample is not None:
        rows = even_spread(rows, sample)
    frames = dataset.read(rows)  # only the frames planned are held
    if not frames:
        raise GptDriverError(f"{data}: split {split!r} has no frames to plan")
    return frames


@dataclass
class SplitPlanning:
    """What a planning run did. outcome: the :class:`~gptdriver.planners.planning.PlanningOutcome`;
    out: the predictions file; valid: plans of this run that parsed; decoding: None for an ``openai:`` model;
    reflection: how often self-reflection fired on this run's plans, changed them, and took a later contact."""

    planner: object
    outcome: object
    out: Path
    valid: int
    seconds: float
    decoding: DecodingConfig | None
    reflection: ReflectionCounts = ReflectionCounts()

    def summary(self) -> str:
        """One line: what was planned, how fast, and how the model decoded."""
        planned, decoding = self.outcome.planned, self.decoding
        rate = f", {planned / self.seconds:.1f} plans/s" if planned else ""
        retried = f"; {self.outcome.retried} of them retried after failing in transit" if self.outcome.retried else ""
        local_constrained = decoding is not None and decoding.constrained
        stats = self.planner.backend.stats if decoding is not None else None
        parts = [
            f"planned {planned} frames ({self.valid} valid{retried}){rate}; {self.outcome.skipped} already in "
            f"{self.out}; reasoning {'on' if self.planner.reasoning else 'off'}, "
            f"constrained {'on' if local_constrained else 'off'}"
        ]
        if local_constrained and decoding.consistent_numbers:
            parts.append(f", {stats.windowed_numbers} numbers kept near a boundary")
        if local_constrained and decoding.weighs_meta_actions and self.planner.reasoning:
            parts.append(f", {stats.weighed_answers} answers weighed over several meta actions")
        if local_constrained and decoding.median_numbers and decoding.samples == 1:
            parts.append(", numbers at the median of the model's belief")
        if decoding is not None and decoding.samples > 1:
            parts.append(f", median of {decoding.samples} sampled trajectories at temperature {decoding.temperature}")
            if decoding.sample_reasoning:
                parts.append(" (reasoning sampled too)")
        if getattr(self.planner, "reflection", False):
            counts = self.reflection
            parts.append(
                f"; reflection fired on {counts.fired} of {planned} frames ({counts.changed} re-planned, "
                f"{counts.later_contact} of them to a later contact with nothing collision-free; "
                f"{counts.fired - counts.changed} kept: nothing met the objects later)"
            )
        else:
            parts.append("; reflection off")
        blend = getattr(self.planner, "proposal_blend", None)
        if blend is not None:
            by_action = f", {len(blend.by_meta_action)} meta actions at their own" if blend.by_meta_action else ""
            parts.append(f"; proposal blended in at share {blend.share:g}{by_action}")
        return "".join(parts)

    def usage(self) -> str | None:
        """An ``openai:`` model's tokens and cost, None for a local one."""
        return None if self.decoding is not None else self.planner.backend.usage_summary().line()


def plan_split(
    spec: ModelSpec,
    frames: Sequence[Frame],
    out: Path,
    decoding: DecodingConfig | None = None,
    *,
    reasoning: bool | None = None,
    workers: int | None = None,
    base_url: str | None = None,
    concurrency: int | None = None,
    retry_failed: bool = True,
    memory_data: str | Path | None = None,
    on_batch: Callable[[list], None] | None = None,
) -> SplitPlanning:
    """Plan ``frames`` with the model ``spec`` names into ``out`` (resumably).

    workers: planning processes for a local model (None: one per CPU core when there are enough
    batches; see :func:`~gptdriver.planners.workers.default_workers`). base_url, concurrency: an
    ``openai:`` model's server and requests in flight. memory_data: a dataset whose train split a
    run's experience memory is rebuilt from. on_batch: called with each batch of new plans.
    """
    from gptdriver.planners.planning import plan_to_file
    from gptdriver.planners.workers import BATCHES_PER_WORKER_ROUND, PlannerPool, default_workers

    out, decoding = Path(out), decoding or DecodingConfig()
    ledger = out.with_suffix(".ledger.jsonl") if spec.is_openai else None
    # Loaded here even when workers plan: it checks the model and names its settings before they
    # start, and then plans a shard of every round itself.
    planner = load_spec_planner(
        spec,
        decoding,
        reasoning=reasoning,
        base_url=base_url,
        concurrency=concurrency,
        ledger=ledger,
        memory_data=memory_data,
    )
    pool = None
    if not spec.is_openai:
        workers = workers or default_workers(planner.backend.model.device.type, len(frames))
        if workers > 1:
            loader = language_planner_loader(spec, decoding, reasoning=reasoning, memory_data=memory_data)
            threads = planner.backend.threads or 1
            pool = PlannerPool(loader, workers, threads=threads, local=planner, chunk=decoding.batch_size)
    valid = 0
    reflection = ReflectionCounts()

    def counted(plans: list) -> None:
        nonlocal valid, reflection
        valid += sum(plan.valid for plan in plans)
        reflection += ReflectionCounts.of(plans)
        if on_batch is not None:
            on_batch(plans)

    started = time.perf_counter()
    try:
        outcome = plan_to_file(
            pool or planner,
            frames,
            out,
            batch_size=decoding.batch_size * (pool.workers * BATCHES_PER_WORKER_ROUND if pool else 1),
            retry_failed=retry_failed,
            on_batch=counted,
        )
    finally:
        if pool is not None:
            pool.close()
    if pool is not None:
        planner.backend.stats = pool.stats
    return SplitPlanning(
        planner,
        outcome,
        out,
        valid,
        time.perf_counter() - started,
        None if spec.is_openai else decoding,
        reflection=reflection,
    )
