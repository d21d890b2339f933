"""The planner server (FastAPI): OpenAI-compatible chat completions, ``/v1/plan`` and ``/health``.

Any OpenAI client can use a local gptdriver model through ``/v1/chat/completions``; ``/v1/plan``
takes an Observation as JSON and answers the planned trajectory. Both go through one
:class:`~gptdriver.serving.batching.BatchingBackend`, so concurrent requests are answered in
batches and the model is only ever called from one thread.

Errors come back in OpenAI's shape, ``{"error": {"message", "type", "code"}}``, so clients show
them as they would OpenAI's.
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
from gptdriver.serving.batching import BatchingBackend
from gptdriver.serving.faults import FaultInjector
from gptdriver.serving.schemas import (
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


def _error(status_code: int, message: str, error_type: str, headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"error": {"message": message, "type": error_type, "param": None, "code": status_code}}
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
) -> FastAPI:
    """The server for one backend.

    planner_factory: builds the ``/v1/plan`` planner around the (batching) backend it is given;
        None leaves ``/v1/plan`` answering 503.
    model_name: the name clients see (``model`` in responses); the backend's name by default.
    default_reasoning: what a chat request without the ``reasoning`` extension asks for (the way
        the served model was trained).
    faults: injected into ``/v1/`` requests, for testing clients; None (the default) injects none.
    samples: trajectories the backend samples per answer (1: greedy), reported by ``/health``.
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
        description="GPT-Driver planning as a service: OpenAI-compatible chat completions and /v1/plan.",
        lifespan=lifespan,
    )
    app.state.batching = batching
    app.state.planner = planner
    app.state.faults = faults

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = "invalid_request_error" if exc.status_code < 500 else "server_error"
        return _error(exc.status_code, str(exc.detail), kind)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in error['loc'] if part != 'body')}: {error['msg']}" for error in exc.errors()
        )
        return _error(400, problems or "invalid request body", "invalid_request_error")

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
        if request.stream:
            raise HTTPException(400, "stream: streaming is not supported by this server")
        if request.n != 1:
            raise HTTPException(400, f"n: this server answers one choice per request, got n={request.n}")
        try:
            prompt = request.chat_prompt()
        except ValueError as exc:
            raise HTTPException(400, str(exc)) from None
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
