"""The server for a language-planner run directory (what ``gptdriver serve --model RUN`` serves)."""

from __future__ import annotations

import copy
from pathlib import Path

from fastapi import FastAPI

from gptdriver.errors import GptDriverError
from gptdriver.planners.lm.backend import TextBackend
from gptdriver.serving.app import create_app
from gptdriver.serving.faults import FaultInjector


def app_for_run(
    run: str | Path,
    *,
    faults: FaultInjector | None = None,
    max_batch: int = 8,
    batch_wait_s: float = 0.005,
) -> FastAPI:
    """Load the run's planner and serve it: chat completions through its backend, ``/v1/plan``
    through the planner itself, both batched. Clients see the run directory's name as the model."""
    run = Path(run)
    if not run.is_dir():
        raise GptDriverError(f"{run}: no such run directory (train one with gptdriver train)")
    from gptdriver.planners.lm.run import load_language_planner

    planner = load_language_planner(run)

    def around(backend: TextBackend):
        # The same planner (encoder, parser, fallback), answering through the batching backend.
        served = copy.copy(planner)
        served.backend = backend
        return served

    return create_app(
        planner.backend,
        planner_factory=around,
        model_name=run.resolve().name,
        faults=faults,
        max_batch=max_batch,
        batch_wait_s=batch_wait_s,
    )
