"""The OpenAI backend: chat completions from OpenAI or any OpenAI-compatible server.

With ``base_url`` the same client talks to vLLM, llama.cpp, Ollama or ``gptdriver serve``. A batch
of prompts is sent concurrently (an asyncio semaphore bounds the requests in flight) and every
prompt ends as a :class:`~gptdriver.language.chat.Completion`: a prompt that exhausts its
retries gets one with ``error`` set, so one bad request never sinks a batch.

Retries (ours, not the SDK's, so that every attempt is counted and explained): 429, 408, 409 and
5xx answers, timeouts, connection errors and malformed bodies are retried with exponential backoff
and jitter, waiting at least as long as a ``Retry-After`` header asks; other 4xx answers (a bad
request, a wrong key, an unknown model) fail the prompt at once, since repeating them cannot help.

Every prompt's outcome goes to a :class:`~gptdriver.planners.lm.ledger.Ledger` (tokens, cost,
answer). Given a ledger file that already holds answers, prompts answered before are not sent
again: a killed planning run resumes without paying twice.

The API key is read from ``OPENAI_API_KEY`` only, and is scrubbed from every error message before
it is logged, recorded or returned.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import os
import random
import re
import threading
import time
from collections.abc import Coroutine, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import PROMPT_TOO_LONG, ChatPrompt, Completion
from gptdriver.planners.lm.backend import TextBackend
from gptdriver.planners.lm.ledger import Ledger, LedgerEntry, LedgerSummary, Prices

log = logging.getLogger(__name__)

OPENAI_PREFIX = "openai:"
API_KEY_VARIABLE = "OPENAI_API_KEY"
# Local OpenAI-compatible servers ignore the key, but the SDK insists on one.
PLACEHOLDER_KEY = "no-key-needed"

T = TypeVar("T")


@dataclass(frozen=True)
class RetryPolicy:
    """How long to wait before attempt ``n + 1``: ``base * 2**n`` capped at ``max_delay_s``, of
    which a random half is jitter (so concurrent clients do not retry in lockstep); never less
    than the server's Retry-After, itself capped at ``max_retry_after_s``."""

    max_retries: int = 5
    base_delay_s: float = 0.5
    max_delay_s: float = 20.0
    max_retry_after_s: float = 60.0

    def delay(self, failed_attempts: int, retry_after_s: float | None, rng: random.Random) -> float:
        backoff = min(self.max_delay_s, self.base_delay_s * 2 ** (failed_attempts - 1))
        wait = backoff * (0.5 + 0.5 * rng.random())
        if retry_after_s is not None:
            wait = max(wait, min(retry_after_s, self.max_retry_after_s))
        return wait


@dataclass(frozen=True)
class _Failure:
    """One failed attempt: why, whether another attempt may help, what the server asked."""

    reason: str
    retryable: bool
    retry_after_s: float | None = None


@dataclass(frozen=True)
class _Answer:
    text: str
    prompt_tokens: int
    completion_tokens: int


def resolve_api_key(base_url: str | None) -> str:
    """The API key, from the environment only. OpenAI itself needs one; a server at ``base_url``
    gets a placeholder when none is set (local servers ignore it)."""
    key = os.environ.get(API_KEY_VARIABLE, "").strip()
    if key:
        return key
    if base_url is None:
        raise GptDriverError(
            f"set {API_KEY_VARIABLE} in the environment to use OpenAI, or pass the base URL of an "
            "OpenAI-compatible server (e.g. --base-url http://127.0.0.1:8000/v1)"
        )
    return PLACEHOLDER_KEY


def redact(text: str, key: str) -> str:
    """``text`` with the API key scrubbed out (error messages may quote request headers). A short
    key (a test's ``x``) goes only where it stands alone, so that it does not eat the x of every word."""
    if not key or key == PLACEHOLDER_KEY:
        return text
    if len(key) >= 8:
        return text.replace(key, "[redacted]")
    return re.sub(rf"(?<![\w-]){re.escape(key)}(?![\w-])", "[redacted]", text)


def prompt_key(model: str, prompt: ChatPrompt, reasoning: bool) -> str:
    """What identifies a request in the ledger: the model, the messages and the reasoning flag."""
    payload = json.dumps({"model": model, "messages": prompt.messages(), "reasoning": reasoning}, sort_keys=True)
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


def _retry_after_seconds(headers: Any) -> float | None:
    """Retry-After (seconds, or retry-after-ms) from response headers; None when absent or a date."""
    if headers is None:
        return None
    for name, scale in (("retry-after-ms", 1e-3), ("retry-after", 1.0)):
        value = headers.get(name)
        if value is None:
            continue
        try:
            seconds = float(value) * scale
        except ValueError:
            continue
        if seconds >= 0:
            return seconds
    return None


def _answer_from(response: Any) -> _Answer | _Failure:
    """Check a parsed chat completion; anything unexpected is a malformed body."""
    choices = getattr(response, "choices", None)
    if not isinstance(choices, list) or not choices:
        return _Failure("malformed response: no choices", retryable=True)
    message = getattr(choices[0], "message", None)
    text = getattr(message, "content", None)
    if not isinstance(text, str):
        return _Failure("malformed response: choice without message content", retryable=True)
    usage = getattr(response, "usage", None)
    prompt_tokens = getattr(usage, "prompt_tokens", None)
    completion_tokens = getattr(usage, "completion_tokens", None)
    if usage is not None and not (isinstance(prompt_tokens, int) and isinstance(completion_tokens, int)):
        return _Failure("malformed response: usage without integer token counts", retryable=True)
    # Some compatible servers send no usage at all; the answer still counts, with 0 tokens.
    return _Answer(text, prompt_tokens or 0, completion_tokens or 0)


class OpenAIBackend:
    """A :class:`TextBackend` over the OpenAI chat-completions API.

    model: the model name (``gpt-4o-mini``, ``ft:gpt-4o-mini-2024-07-18:org::id``, or whatever
        the server at ``base_url`` serves).
    base_url: an OpenAI-compatible server, e.g. ``http://127.0.0.1:8000/v1``; None for OpenAI.
    max_concurrency: requests in flight at once.
    max_retries: further attempts after the first (a ``retry_policy`` given replaces it and the
        default backoff).
    timeout: seconds for one attempt.
    max_tokens: the completion budget per request, None to leave it to the server.
    price_in, price_out: US dollars per million prompt / completion tokens, for the ledger.
    ledger: a Ledger, or a JSONL path for one; answers already in the file are reused.
    seed: seeds the retry jitter.
    progress: show a progress bar while a batch is answered.
    """

    converses = True  # chat models answer a follow-up turn (self-reflection's second turn)

    def __init__(
        self,
        model: str,
        *,
        base_url: str | None = None,
        max_concurrency: int = 8,
        max_retries: int = 5,
        timeout: float = 60.0,
        temperature: float = 0.0,
        max_tokens: int | None = None,
        price_in: float = 0.0,
        price_out: float = 0.0,
        ledger: Ledger | str | Path | None = None,
        retry_policy: RetryPolicy | None = None,
        seed: int = 0,
        progress: bool = False,
    ):
        if not model:
            raise GptDriverError("the OpenAI backend needs a model name, e.g. openai:gpt-4o-mini")
        if max_concurrency < 1:
            raise GptDriverError(f"max_concurrency must be at least 1, got {max_concurrency}")
        if max_retries < 0:
            raise GptDriverError(f"max_retries must be non-negative, got {max_retries}")
        if timeout <= 0:
            raise GptDriverError(f"timeout must be positive, got {timeout}")
        self._key = resolve_api_key(base_url)
        self.model = model
        self.name = f"{OPENAI_PREFIX}{model}"
        self.base_url = base_url
        self.max_concurrency = max_concurrency
        self.timeout = timeout
        self.temperature = temperature
        self.max_tokens = max_tokens
        self.prices = Prices(price_in, price_out)
        self.ledger = ledger if isinstance(ledger, Ledger) else Ledger(ledger)
        self.retry_policy = retry_policy or RetryPolicy(max_retries=max_retries)
        self._rng = random.Random(seed)
        self.progress = progress
        self.reused = 0  # prompts answered from the ledger instead of the API, this process

    def __repr__(self) -> str:  # never shows the key
        return (
            f"OpenAIBackend(model={self.model!r}, base_url={self.base_url!r}, max_concurrency={self.max_concurrency})"
        )

    def _redact(self, text: str) -> str:
        return redact(text, self._key)

    def complete(self, prompts: Sequence[ChatPrompt], *, reasoning: bool = True) -> list[Completion]:
        """One Completion per prompt, in order; never raises for a failed request."""
        if not prompts:
            return []
        return _run(self._complete_all(list(prompts), reasoning))

    def usage_summary(self) -> LedgerSummary:
        """What this process's requests cost (prompts reused from the ledger are not in it)."""
        return self.ledger.session_summary()

    async def _complete_all(self, prompts: list[ChatPrompt], reasoning: bool) -> list[Completion]:
        from openai import AsyncOpenAI
        from rich.progress import Progress

        keys = [prompt_key(self.model, p, reasoning) for p in prompts]
        semaphore = asyncio.Semaphore(self.max_concurrency)
        with Progress(disable=not self.progress, transient=True) as bar:
            task = bar.add_task(f"{self.name}: requests", total=len(prompts))
            async with AsyncOpenAI(
                api_key=self._key, base_url=self.base_url, timeout=self.timeout, max_retries=0
            ) as client:

                async def one(prompt: ChatPrompt, key: str) -> Completion:
                    entry = self.ledger.answer(key) if self.ledger.path is not None else None
                    if entry is not None:
                        self.reused += 1
                        completion = Completion(entry.text, entry.prompt_tokens, entry.completion_tokens, 0.0)
                    else:
                        async with semaphore:
                            completion = await self._complete_one(client, prompt, key)
                    bar.advance(task)
                    return completion

                return list(await asyncio.gather(*(one(p, k) for p, k in zip(prompts, keys))))

    async def _complete_one(self, client: Any, prompt: ChatPrompt, key: str) -> Completion:
        started = time.perf_counter()
        attempts = 0
        while True:
            attempts += 1
            outcome = await self._attempt(client, prompt)
            if isinstance(outcome, _Answer):
                latency = time.perf_counter() - started
                self.ledger.record(
                    LedgerEntry(
                        model=self.model,
                        prompt_tokens=outcome.prompt_tokens,
                        completion_tokens=outcome.completion_tokens,
                        cost_usd=self.prices.cost(outcome.prompt_tokens, outcome.completion_tokens),
                        latency_s=latency,
                        attempts=attempts,
                        prompt_key=key,
                        text=outcome.text,
                    )
                )
                return Completion(outcome.text, outcome.prompt_tokens, outcome.completion_tokens, latency)
            reason = self._redact(outcome.reason)
            if not outcome.retryable or attempts > self.retry_policy.max_retries:
                latency = time.perf_counter() - started
                error = f"{reason} (gave up after {attempts} attempt{'s' if attempts > 1 else ''})"
                log.warning("%s: %s", self.name, error)
                self.ledger.record(LedgerEntry(self.model, 0, 0, 0.0, latency, attempts, error=error, prompt_key=key))
                return Completion("", 0, 0, latency, error=error)
            wait = self.retry_policy.delay(attempts, outcome.retry_after_s, self._rng)
            log.info("%s: attempt %d failed (%s); retrying in %.2f s", self.name, attempts, reason, wait)
            await asyncio.sleep(wait)

    async def _attempt(self, client: Any, prompt: ChatPrompt) -> _Answer | _Failure:
        import openai
        import pydantic

        request: dict[str, Any] = {"model": self.model, "messages": prompt.messages(), "temperature": self.temperature}
        if self.max_tokens is not None:
            request["max_tokens"] = self.max_tokens
        try:
            response = await client.chat.completions.create(**request)
        except openai.APITimeoutError:
            return _Failure(f"timeout after {self.timeout:g} s", retryable=True)
        except openai.APIConnectionError as exc:
            return _Failure(f"connection error: {exc.__cause__ or exc}", retryable=True)
        except openai.APIStatusError as exc:
            status = exc.status_code
            if getattr(exc, "code", None) == "context_length_exceeded":  # final: the prompt never fits
                return _Failure(f"{PROMPT_TOO_LONG}: {exc.message}", retryable=False)
            retryable = status in (408, 409, 429) or status >= 500
            return _Failure(exc.message, retryable, _retry_after_seconds(exc.response.headers))
        except openai.APIResponseValidationError as exc:
            return _Failure(f"malformed response: {exc.message}", retryable=True)
        except (json.JSONDecodeError, pydantic.ValidationError, UnicodeDecodeError) as exc:
            return _Failure(f"malformed response: {type(exc).__name__}: {str(exc)[:200]}", retryable=True)
        return _answer_from(response)


def _run(coroutine: Coroutine[Any, Any, T]) -> T:
    """Run a coroutine to the end from synchronous code, also when called inside a running event
    loop (a notebook, a server): then it runs on a loop of its own in a helper thread."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coroutine)
    result: list[T] = []
    errors: list[BaseException] = []

    def target() -> None:
        try:
            result.append(asyncio.run(coroutine))
        except BaseException as exc:  # re-raised in the caller's thread
            errors.append(exc)

    thread = threading.Thread(target=target, name="openai-backend")
    thread.start()
    thread.join()
    if errors:
        raise errors[0]
    return result[0]


def backend_from_spec(spec: str, **options: Any) -> TextBackend:
    """The backend a ``--model openai:MODEL`` option names.

    options are :class:`OpenAIBackend`'s keyword arguments (base_url, max_concurrency,
    max_retries, timeout, temperature, max_tokens, price_in, price_out, ledger, ...); those set to
    None are left at their defaults, so a CLI can pass its options through unchanged.
    """
    if not spec.startswith(OPENAI_PREFIX) or not spec[len(OPENAI_PREFIX) :]:
        raise GptDriverError(f"model spec {spec!r}: expected openai:MODEL, e.g. openai:gpt-4o-mini")
    return OpenAIBackend(spec[len(OPENAI_PREFIX) :], **{k: v for k, v in options.items() if v is not None})
