"""The planner server (FastAPI): OpenAI-compatible chat completions, ``/v1/plan`` and ``/health``.

Any OpenAI client can use a local gptdriver model through ``/v1/chat/completions``; ``/v1/plan``
takes an Observation as JSON and answers the planned trajectory. Both go through one
:class:`~gptdriver.serving.batching.BatchingBackend`, so concurrent requests are answered in
batches and the model is only ever called from one thread.

Errors come back in OpenAI's shape, ``{"error": {"message", "type", "code"}}``, so clients show
them as they would OpenAI's, with OpenAI's and vLLM's codes: an unknown model is 404
``model_not_found``, a prompt longer than the model takes is 400 ``context_length_exceeded``
(found before any decoding), a missing or wrong key 401 ``invalid_api_key``. ``/v1/plan`` answers
422 for an observation outside its bounds (coordinates within 10 km, at most ``MAX_OBJECTS``
objects). Every request first passes :class:`~gptdriver.serving.guard.RequestGuard` (key, size,
safe JSON).
"""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from gptdriver.errors import FrameError
from gptdriver.planners.base import Planner
from gptdriver.planners.lm.backend import TextBackend
from gptdriver.safejson import COORDINATE_BOUND_M
from gptdriver.serving.batching import BatchingBackend
from gptdriver.serving.context import PromptBudget
from gptdriver.serving.faults import FaultInjector
from gptdriver.serving.guard import BODY_LIMITS, DEFAULT_MAX_BODY_BYTES, RequestGuard, error_body
from gptdriver.serving.schemas import (
    MAX_OBJECTS,
    AssistantMessage,
    ChatCompletionRequest,
    ChatCompletionResponse,
    Choice,
    HealthResponse,
    ModelCard,
    ModelList,
    PlanRequest,
    PlanResponse,
    Usage,
)

PlannerFactory = Callable[[TextBackend], Planner]


class _OpenAIError(Exception):
    """An error answer with OpenAI's code string (``model_not_found``, ``context_length_exceeded``)."""

    def __init__(self, status_code: int, message: str, code: str):
        self.status_code, self.message, self.code = status_code, message, code


def _error(
    status_code: int,
    message: str,
    error_type: str,
    headers: dict[str, str] | None = None,
    code: str | int | None = None,
) -> JSONResponse:
    body = error_body(message, error_type, status_code if code is None else code)
    return JSONResponse(body, status_code=status_code, headers=headers)


def create_app(
    backend: TextBackend,
    *,
    planner_factory: PlannerFactory | None = None,
    model_name: str | None = None,
    default_reasoning: bool = True,
    faults: FaultInjector | None = None,
    max_batch: int = 8,
    batch_wait_s: float = 0.005,
    samples: int = 1,
    prompt_budget: PromptBudget | None = None,
    api_key: str | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
) -> FastAPI:
    """The server for one backend.

    planner_factory: builds the ``/v1/plan`` planner around the (batching) backend it is given;
        None leaves ``/v1/plan`` answering 503.
    model_name: the name clients see (``model`` in responses); the backend's name by default.
    default_reasoning: what a chat request without the ``reasoning`` extension asks for (the way
        the served model was trained).
    faults: injected into ``/v1/`` requests, for testing clients; None (the default) injects none.
    samples: trajectories the backend samples per answer (1: greedy), reported by ``/health``.
    prompt_budget: the longest prompt the backend takes (checked before batching); None: no limit.
    api_key: the bearer token ``/v1/`` requests must carry; None serves everyone.
    max_body_bytes: larger request bodies are refused with 413.
    """
    batching = BatchingBackend(backend, max_batch=max_batch, max_wait_s=batch_wait_s)
    planner = planner_factory(batching) if planner_factory is not None else None
    served_name = model_name or backend.name
    started = int(time.time())

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        with batching:
            yield

    app = FastAPI(
        title="gptdriver planner",
        description=(
            "GPT-Driver planning as a service: OpenAI-compatible chat completions and /v1/plan. "
            f"Limits: request bodies up to {max_body_bytes} bytes (413 beyond), "
            f"JSON nested at most {BODY_LIMITS.max_depth} deep; "
            f"/v1/plan takes at most {MAX_OBJECTS} objects per observation and coordinates, speeds and sizes within "
            f"{COORDINATE_BOUND_M:g} (metres, m/s) of the ego (422 beyond). An unknown model is 404 model_not_found, "
            "a prompt too long for the model 400 context_length_exceeded"
            + (", and /v1/ requests need 'Authorization: Bearer KEY' (401 otherwise)." if api_key else ".")
        ),
        lifespan=lifespan,
    )
    app.add_middleware(RequestGuard, api_key=api_key, max_body_bytes=max_body_bytes)
    app.state.batching = batching
    app.state.model_name = served_name
    app.state.planner = planner
    app.state.faults = faults

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = "invalid_request_error" if exc.status_code < 500 else "server_error"
        return _error(exc.status_code, str(exc.detail), kind)

    @app.exception_handler(_OpenAIError)
    async def openai_error(_: Request, exc: _OpenAIError) -> JSONResponse:
        return _error(exc.status_code, exc.message, "invalid_request_error", code=exc.code)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in error['loc'] if part != 'body')}: {error['msg']}"
            for error in exc.errors()
        )
        # Chat requests answer as OpenAI does (400); an observation that is not one is unprocessable.
        status = 422 if request.url.path == "/v1/plan" else 400
        return _error(status, problems or "invalid request body", "invalid_request_error")

    if faults is not None:

        @app.middleware("http")
        async def inject_faults(request: Request, call_next):
            fault = faults.take() if request.url.path.startswith("/v1/") else None
            if fault is None:
                return await call_next(request)
            if fault.kind == "slow":
                await asyncio.sleep(fault.seconds)
                return await call_next(request)
            if fault.kind == "status":
                headers = {"Retry-After": f"{fault.retry_after_s:g}"} if fault.retry_after_s is not None else None
                code = fault.status_code
                kind = "rate_limit_error" if code == 429 else "server_error" if code >= 500 else "invalid_request_error"
                return _error(code, f"injected fault: HTTP {code}", kind, headers)
            return Response(b'{"id": "chatcmpl-injected", "choices": [{"mess', media_type="application/json")

    @app.get("/health")
    def health() -> HealthResponse:
        return HealthResponse(model=served_name, backend=backend.name, planner=planner is not None, samples=samples)

    @app.get("/v1/models")
    def models() -> ModelList:
        return ModelList(data=[ModelCard(id=served_name, created=started)])

    @app.post("/v1/chat/completions")
    def chat_completions(request: ChatCompletionRequest) -> ChatCompletionResponse:
        if request.model != served_name:
            raise _OpenAIError(
                404,
                f"The model '{request.model}' does not exist; this server serves '{served_name}'",
                "model_not_found",
            )
        if request.stream:
            raise HTTPException(400, "stream: streaming is not supported by this server")
        if request.n != 1:
            raise HTTPException(400, f"n: this server answers one choice per request, got n={request.n}")
        try:
            prompt = request.chat_prompt()
        except ValueError as exc:
            raise HTTPException(400, str(exc)) from None
        too_long = prompt_budget.problem(prompt) if prompt_budget is not None else None
        if too_long:
            raise _OpenAIError(400, too_long, "context_length_exceeded")
        reasoning = default_reasoning if request.reasoning is None else request.reasoning
        completion = batching.complete([prompt], reasoning=reasoning)[0]
        if completion.error is not None:
            raise HTTPException(500, f"the backend failed: {completion.error}")
        return ChatCompletionResponse(
            id=f"chatcmpl-{uuid.uuid4().hex}",
            created=int(time.time()),
            model=served_name,
            choices=[Choice(index=0, message=AssistantMessage(content=completion.text))],
            usage=Usage(
                prompt_tokens=completion.prompt_tokens,
                completion_tokens=completion.completion_tokens,
                total_tokens=completion.prompt_tokens + completion.completion_tokens,
            ),
        )

    @app.post("/v1/plan")
    def plan(request: PlanRequest) -> PlanResponse:
        if planner is None:
            raise HTTPException(503, "this server has no planner; it serves /v1/chat/completions only")
        try:
            observation = request.observation.to_observation()
        except FrameError as exc:
            raise HTTPException(422, str(exc)) from None
        return PlanResponse.from_plan(planner.plan([observation])[0])

    return app
