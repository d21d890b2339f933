"""The server for a language planner (what ``gptdriver serve --model RUN`` serves)."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI

from gptdriver.planners.lm.backend import TextBackend
from gptdriver.planners.lm.decoding import DecodingConfig
from gptdriver.serving.app import create_app
from gptdriver.serving.faults import FaultInjector


def app_for_run(
    spec: str | Path,
    *,
    faults: FaultInjector | None = None,
    max_batch: int = 8,
    batch_wait_s: float = 0.005,
    decoding: DecodingConfig | None = None,
    api_key: str | None = None,
) -> FastAPI:
    """Load a local language planner (a model spec: a run directory, ``embedded`` or ``hf:PATH``)
    and serve it: chat completions through its backend, ``/v1/plan`` through the planner, both
    batched. Clients see a run directory's name as the model's.

    decoding: how the model decodes; with ``decoding.samples`` K > 1 every answer carries the
    median of K sampled trajectories; ``decoding.reflection`` re-plans ``/v1/plan`` answers that
    collide with a predicted object.
    api_key: the bearer token clients must send (None: none needed).
    """
    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.planners.spec import load_language_planner
    from gptdriver.serving.context import local_prompt_budget

    decoding = decoding or DecodingConfig()
    loaded = load_language_planner(spec, decoding)

    def around(backend: TextBackend) -> LanguageModelPlanner:
        # The same prompts, parser and reasoning setting, answering through the batching backend.
        return LanguageModelPlanner(
            backend,
            loaded.encoder,
            reasoning=loaded.reasoning,
            strict=loaded.strict,
            run_dir=loaded.run_dir,
            reflection=loaded.reflection,
            second_turn=loaded.second_turn,
            candidate_sources=loaded.candidate_sources,
        )

    return create_app(
        loaded.backend,
        planner_factory=around,
        model_name=loaded.run_dir.resolve().name if loaded.run_dir is not None else str(spec),
        default_reasoning=loaded.reasoning,
        faults=faults,
        max_batch=max_batch,
        batch_wait_s=batch_wait_s,
        samples=decoding.samples,
        prompt_budget=local_prompt_budget(loaded.backend),
        api_key=api_key,
    )
