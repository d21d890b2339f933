"""The server for a language planner (what ``gptdriver serve --model RUN`` serves)."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI

from gptdriver.planners.lm.backend import TextBackend
from gptdriver.serving.app import create_app
from gptdriver.serving.faults import FaultInjector


def app_for_run(
    spec: str | Path,
    *,
    faults: FaultInjector | None = None,
    max_batch: int = 8,
    batch_wait_s: float = 0.005,
    sampling=None,
    api_key: str | None = None,
) -> FastAPI:
    """Load a language planner (a run directory, ``embedded`` or ``hf:PATH``) and serve it: chat
    completions through its backend, ``/v1/plan`` through the planner, both batched. Clients see
    a run directory's name as the model's.

    sampling: a :class:`~gptdriver.planners.lm.generation.TrajectorySampling`; every answer then
    carries the median of its sampled trajectories. None decodes greedily.
    api_key: the bearer token clients must send (None: none needed).
    """
    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.planners.lm.run import load_language_planner
    from gptdriver.serving.context import local_prompt_budget

    loaded = load_language_planner(spec, sampling=sampling)

    def around(backend: TextBackend) -> LanguageModelPlanner:
        # The same prompts, parser and reasoning setting, answering through the batching backend.
        return LanguageModelPlanner(
            backend, loaded.encoder, reasoning=loaded.reasoning, strict=loaded.strict, run_dir=loaded.run_dir
        )

    return create_app(
        loaded.backend,
        planner_factory=around,
        model_name=loaded.run_dir.resolve().name if loaded.run_dir is not None else str(spec),
        default_reasoning=loaded.reasoning,
        faults=faults,
        max_batch=max_batch,
        batch_wait_s=batch_wait_s,
        samples=sampling.samples if sampling is not None else 1,
        prompt_budget=local_prompt_budget(loaded.backend),
        api_key=api_key,
    )
