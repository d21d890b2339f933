"""The OpenAI backend against our own server on loopback, with injected faults."""

from __future__ import annotations

import asyncio
import json
import logging
import random
import subprocess
import sys
import time

import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from gptdriver.dataset.predictions import read_predictions
from gptdriver.errors import GptDriverError
from gptdriver.language.chat import ChatPrompt
from gptdriver.planners.lm.ledger import Ledger, read_ledger
from gptdriver.planners.lm.openai_backend import OpenAIBackend, RetryPolicy, backend_from_spec, prompt_key
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.planning import plan_to_file
from gptdriver.serving.app import create_app
from gptdriver.serving.faults import FaultInjector, malformed, slow, status
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend

FAST_RETRIES = RetryPolicy(max_retries=4, base_delay_s=0.01, max_delay_s=0.05)
SECRET = "sk-test-0123456789abcdefSECRET"


def prompts(n: int) -> list[ChatPrompt]:
    # Frame i's user message has i + 1 words, so the fake's prompt token count tells prompts apart.
    return [ChatPrompt("You plan.", " ".join(["word"] * (i + 1))) for i in range(n)]


@pytest.fixture
def served():
    """A server over the fixed-answer test double, with an (initially empty) fault plan."""
    fake = FixedAnswerBackend()
    faults = FaultInjector()
    with ServerThread(create_app(fake, model_name="fake-model", faults=faults)) as server:
        yield server, fake, faults


def backend(server: ServerThread, **options) -> OpenAIBackend:
    options = {"max_concurrency": 1, "timeout": 5.0, "retry_policy": FAST_RETRIES, **options}
    return OpenAIBackend("fake-model", base_url=server.base_url + "/v1", **options)


def test_a_batch_comes_back_in_order_with_token_counts(served):
    server, fake, _ = served
    client = backend(server, max_concurrency=4)
    completions = client.complete(prompts(6))
    assert [c.text for c in completions] == [FixedAnswerBackend.answer()] * 6
    assert [c.prompt_tokens for c in completions] == [2 + i + 1 for i in range(6)]  # "You plan." + i+1 words
    assert all(c.error is None and c.completion_tokens > 0 for c in completions)
    assert len(fake.prompts) == 6
    summary = client.usage_summary()
    assert summary.requests == 6 and summary.failed == 0 and summary.attempts == 6
    assert summary.prompt_tokens == sum(c.prompt_tokens for c in completions)


def test_rate_limits_server_errors_and_malformed_bodies_are_retried(served):
    server, fake, faults = served
    faults.add(status(429, retry_after_s=0.3), status(500), status(503), malformed())
    client = backend(server)
    (completion,) = client.complete(prompts(1))
    assert completion.error is None and completion.text == FixedAnswerBackend.answer()
    assert len(faults.injected) == 4 and faults.pending() == 0
    (entry,) = client.ledger.session_entries()
    assert entry.attempts == 5 and entry.error is None
    # Our backoff is at most 0.05 s; only the Retry-After header makes the wait this long.
    assert completion.latency_s >= 0.3
    assert len(fake.prompts) == 1  # faults answered before the model was asked


def test_a_slow_server_times_out_and_the_retry_succeeds(served):
    server, _, faults = served
    faults.add(slow(1.0))
    client = backend(server, timeout=0.3)
    (completion,) = client.complete(prompts(1))
    assert completion.error is None
    assert client.ledger.session_entries()[0].attempts == 2


@pytest.mark.parametrize(
    "body, reason",
    [
        ({"object": "chat.completion"}, "no choices"),
        ({"choices": [{"index": 0, "message": {"role": "assistant"}}]}, "choice without message content"),
        (
            {
                "choices": [{"index": 0, "message": {"role": "assistant", "content": "x"}}],
                "usage": {"prompt_tokens": "many"},
            },
            "usage without integer token counts",
        ),
    ],
)
def test_well_formed_json_of_the_wrong_shape_is_a_malformed_body(body, reason):
    odd = FastAPI()
    calls = []

    @odd.post("/v1/chat/completions")
    async def complete() -> JSONResponse:
        calls.append(1)
        return JSONResponse(body)

    with ServerThread(odd) as server:
        (completion,) = backend(server, retry_policy=RetryPolicy(max_retries=1, base_delay_s=0.01)).complete(prompts(1))
    assert completion.error.startswith(f"malformed response: {reason}") and len(calls) == 2


def test_a_prompt_that_exhausts_its_retries_fails_alone(served):
    server, _, faults = served
    faults.add(status(500), status(500), status(500))
    client = backend(server, retry_policy=RetryPolicy(max_retries=2, base_delay_s=0.01, max_delay_s=0.02))
    first, second = client.complete(prompts(2))  # concurrency 1: the first prompt takes all three faults
    assert first.error is not None and "500" in first.error and "3 attempts" in first.error
    assert first.text == "" and first.prompt_tokens == 0
    assert second.error is None and second.text == FixedAnswerBackend.answer()
    summary = client.usage_summary()
    assert summary.failed == 1 and summary.attempts == 4


def test_client_errors_are_not_retried(served):
    server, _, faults = served
    faults.add(status(401), status(404))
    client = backend(server)
    first, second = client.complete(prompts(2))
    assert "401" in first.error and "1 attempt)" in first.error
    assert "404" in second.error
    assert faults.pending() == 0


def test_unreachable_server_fails_every_prompt_without_raising():
    with ServerThread(create_app(FixedAnswerBackend(), model_name="m")) as server:
        url = server.base_url + "/v1"
    # The server is stopped: its port refuses connections.
    client = OpenAIBackend("m", base_url=url, timeout=1.0, retry_policy=RetryPolicy(max_retries=1, base_delay_s=0.01))
    completions = client.complete(prompts(3))
    assert all(c.error is not None and "connection error" in c.error for c in completions)


@pytest.mark.parametrize("concurrency", [1, 4])
def test_concurrent_requests_are_in_flight_together(concurrency):
    fake = FixedAnswerBackend(seconds_per_call=0.1)
    app = create_app(fake, model_name="fake-model", max_batch=8)
    with ServerThread(app) as server:
        backend(server, max_concurrency=concurrency).complete(prompts(8))
    sizes = app.state.batching.batch_sizes
    assert sum(sizes) == 8
    # The server batches what is waiting while the model works: only concurrent requests wait together.
    assert max(sizes) == 1 if concurrency == 1 else max(sizes) > 1


def test_complete_works_inside_a_running_event_loop(served):
    server, _, _ = served
    client = backend(server)

    async def inside() -> list:
        return client.complete(prompts(2))

    assert all(c.error is None for c in asyncio.run(inside()))


def test_the_ledger_file_records_tokens_and_cost(served, tmp_path):
    server, _, _ = served
    path = tmp_path / "ledger.jsonl"
    client = backend(server, ledger=path, price_in=2.0, price_out=10.0)
    completions = client.complete(prompts(3))
    entries = read_ledger(path)
    assert len(entries) == 3 and {e.model for e in entries} == {"fake-model"}
    prompt_tokens = sum(c.prompt_tokens for c in completions)
    completion_tokens = sum(c.completion_tokens for c in completions)
    assert sum(e.cost_usd for e in entries) == pytest.approx((2.0 * prompt_tokens + 10.0 * completion_tokens) / 1e6)
    assert Ledger(path).file_summary().prompt_tokens == prompt_tokens


def test_answers_in_the_ledger_are_not_requested_again(served, tmp_path):
    server, fake, _ = served
    path = tmp_path / "ledger.jsonl"
    backend(server, ledger=path).complete(prompts(3))
    again = backend(server, ledger=path)
    completions = again.complete(prompts(5))
    assert all(c.error is None for c in completions)
    assert len(fake.prompts) == 5  # 3 the first time, only the 2 new ones the second
    assert again.reused == 3 and again.usage_summary().requests == 2
    keys = [e.prompt_key for e in read_ledger(path)]
    assert len(keys) == len(set(keys)) == 5


def test_a_failed_prompt_is_requested_again_on_resume(served, tmp_path):
    server, fake, faults = served
    path = tmp_path / "ledger.jsonl"
    faults.add(status(400))
    (failed,) = backend(server, ledger=path).complete(prompts(1))
    assert failed.error is not None
    (retried,) = backend(server, ledger=path).complete(prompts(1))
    assert retried.error is None and len(fake.prompts) == 1


KILLED_RUN = """
import sys
from gptdriver.planners.lm.openai_backend import OpenAIBackend
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.planning import plan_to_file
from gptdriver.testing import make_frame
url, ledger, out, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
frames = [make_frame(f"f{i:02d}", speed=1.0 + i) for i in range(n)]
planner = LanguageModelPlanner(OpenAIBackend("fake-model", base_url=url, ledger=ledger, max_concurrency=2))
plan_to_file(planner, frames, out, batch_size=4)
"""


def test_a_planning_run_killed_midway_resumes_without_duplicates(served, tmp_path):
    server, fake, _ = served
    fake.seconds_per_call = 0.05
    ledger, out, n = tmp_path / "ledger.jsonl", tmp_path / "plans.jsonl", 24
    url = server.base_url + "/v1"
    run = subprocess.Popen([sys.executable, "-c", KILLED_RUN, url, str(ledger), str(out), str(n)])
    try:
        deadline = time.monotonic() + 60
        # Kill it in the middle of a batch: answers paid for, but the batch's plans not yet written.
        while len(read_ledger(ledger)) < 10:
            assert run.poll() is None, "the run ended before it was killed"
            assert time.monotonic() < deadline, "the run made no progress"
            time.sleep(0.01)
        run.kill()
    finally:
        run.kill()
        run.wait(timeout=10)
    paid_before = len(read_ledger(ledger))
    planned_before = len(read_predictions(out)) if out.exists() else 0
    assert planned_before < n and paid_before < n

    frames = [make_frame(f"f{i:02d}", speed=1.0 + i) for i in range(n)]
    backend = OpenAIBackend("fake-model", base_url=url, ledger=ledger, max_concurrency=2)
    outcome = plan_to_file(LanguageModelPlanner(backend), frames, out, batch_size=4)
    assert (outcome.planned, outcome.skipped) == (n - planned_before, planned_before)
    plans = read_predictions(out)  # raises on a token written twice
    assert sorted(plans) == sorted(f.token for f in frames) and all(p.valid for p in plans.values())
    # Answers paid for before the kill are reused, not bought again...
    assert backend.reused == paid_before - planned_before
    assert backend.usage_summary().requests == n - paid_before
    # ...so only requests in flight at the kill (at most max_concurrency) reached the server twice.
    assert n <= len(fake.prompts) <= n + 2
    keys = [e.prompt_key for e in read_ledger(ledger)]
    assert len(keys) == len(set(keys)) == n


def test_the_api_key_is_never_logged_or_recorded(monkeypatch, tmp_path, caplog):
    """A server that quotes the request's Authorization header back in its error message."""
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    seen: list[str] = []
    leaky = FastAPI()

    @leaky.post("/v1/chat/completions")
    async def complete(request: Request) -> JSONResponse:
        seen.append(request.headers["authorization"])
        return JSONResponse({"error": {"message": f"bad key: {request.headers['authorization']}"}}, status_code=500)

    path = tmp_path / "ledger.jsonl"
    with caplog.at_level(logging.DEBUG), ServerThread(leaky) as server:
        client = OpenAIBackend(
            "m",
            base_url=server.base_url + "/v1",
            ledger=path,
            retry_policy=RetryPolicy(max_retries=1, base_delay_s=0.01),
        )
        (completion,) = client.complete(prompts(1))
    assert seen == [f"Bearer {SECRET}"] * 2  # the key was sent, and quoted back
    assert "bad key" in completion.error and "[redacted]" in completion.error
    assert SECRET not in completion.error
    assert SECRET not in path.read_text()
    assert SECRET not in caplog.text and "[redacted]" in caplog.text
    assert SECRET not in repr(client)


def test_without_a_key_openai_itself_is_refused(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(GptDriverError, match="OPENAI_API_KEY"):
        OpenAIBackend("gpt-4o-mini")


def test_backend_from_spec(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    made = backend_from_spec("openai:ft:gpt-4o-mini:org::abc", base_url="http://127.0.0.1:9/v1", timeout=None)
    assert isinstance(made, OpenAIBackend) and made.model == "ft:gpt-4o-mini:org::abc"
    assert made.name == "openai:ft:gpt-4o-mini:org::abc" and made.timeout == 60.0  # None keeps the default
    for bad in ("hf:gpt2", "openai:", "gpt-4o-mini"):
        with pytest.raises(GptDriverError, match="openai:MODEL"):
            backend_from_spec(bad, base_url="http://127.0.0.1:9/v1")


@pytest.mark.parametrize(
    "options, problem",
    [
        ({"max_concurrency": 0}, "max_concurrency"),
        ({"max_retries": -1}, "max_retries"),
        ({"timeout": 0}, "timeout"),
        ({"price_in": -1.0}, "prices"),
    ],
)
def test_bad_options_are_refused(options, problem):
    with pytest.raises(GptDriverError, match=problem):
        OpenAIBackend("m", base_url="http://127.0.0.1:9/v1", **options)


def test_backoff_grows_is_jittered_and_honours_retry_after():
    policy = RetryPolicy(base_delay_s=1.0, max_delay_s=8.0, max_retry_after_s=30.0)
    rng = random.Random(0)
    for attempt, ceiling in [(1, 1.0), (2, 2.0), (3, 4.0), (4, 8.0), (9, 8.0)]:
        waits = [policy.delay(attempt, None, rng) for _ in range(200)]
        assert ceiling / 2 <= min(waits) and max(waits) <= ceiling
        assert max(waits) - min(waits) > ceiling / 4  # jitter spreads the clients out
    assert policy.delay(1, 5.0, rng) >= 5.0
    assert policy.delay(1, 1000.0, rng) == 30.0  # a Retry-After beyond reason is capped


def test_prompt_keys_tell_requests_apart():
    one, two = prompts(2)
    assert prompt_key("m", one, True) == prompt_key("m", ChatPrompt(one.system, one.user), True)
    keys = {
        prompt_key("m", one, True),
        prompt_key("m", two, True),
        prompt_key("m", one, False),
        prompt_key("n", one, True),
    }
    assert len(keys) == 4


def test_ledger_lines_are_json(served, tmp_path):
    server, _, _ = served
    path = tmp_path / "ledger.jsonl"
    backend(server, ledger=path).complete(prompts(2))
    for line in path.read_text().splitlines():
        record = json.loads(line)
        assert set(record) >= {"model", "prompt_tokens", "completion_tokens", "cost_usd", "attempts", "error"}


def test_a_short_key_is_redacted_only_where_it_stands_alone():
    from gptdriver.planners.lm.openai_backend import redact

    assert redact("maximum context; Bearer x", "x") == "maximum context; Bearer [redacted]"
    assert (
        redact("Bearer%20sk-abcdefgh1234 and sk-abcdefgh1234", "sk-abcdefgh1234")
        == "Bearer%20[redacted] and [redacted]"
    )


def test_a_colliding_answer_gets_a_second_turn_naming_the_object_and_the_time():
    """Self-reflection over the API: the first answer drives through a car parked 15 m ahead; the
    follow-up request carries the conversation and names the car and the time, and its answer is used."""
    import numpy as np

    from gptdriver.language import formatting

    straight = np.column_stack([np.zeros(6), 5.0 * np.arange(1, 7)])
    left = np.column_stack([[-1.0, -2.5, -3.5, -3.5, -3.5, -3.5], 5.0 * np.arange(1, 7)])
    requests = []
    chat = FastAPI()

    @chat.post("/v1/chat/completions")
    async def complete(request: Request) -> JSONResponse:
        body = await request.json()
        requests.append(body["messages"])
        trajectory = left if len(body["messages"]) > 2 else straight
        text = "Meta Action: MOVE FORWARD\nTrajectory:\n" + formatting.point_list(trajectory)
        return JSONResponse(
            {
                "id": "x",
                "object": "chat.completion",
                "created": 0,
                "model": "fake-model",
                "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
                "usage": {"prompt_tokens": 50 * len(body["messages"]), "completion_tokens": 30, "total_tokens": 0},
            }
        )

    parked = {"xy": (0.0, 15.0), "predicted": np.tile([0.0, 15.0], (6, 1))}
    frames = [make_frame(token="hit", speed=10.0, objects=[parked]), make_frame(token="clear", speed=10.0)]
    with ServerThread(chat) as server:
        planner = LanguageModelPlanner(backend(server))
        plans = planner.plan([frame.observation for frame in frames])
    assert planner.second_turn and len(requests) == 3  # two first turns, one second
    (second,) = [messages for messages in requests if len(messages) > 2]
    assert [m["role"] for m in second] == ["system", "user", "assistant", "user"]
    assert second[2]["content"].endswith(formatting.point_list(straight))
    question = second[3]["content"]
    assert "car now at (0.00,15.00)" in question and "at 1 s" in question
    hit, clear = plans
    np.testing.assert_allclose(hit.trajectory, left)
    assert hit.reflection.replaced_by == "second turn" and hit.reflection.time_s == 1.0
    assert (hit.prompt_tokens, hit.completion_tokens) == (100 + 200, 60)  # both turns are paid for
    assert clear.reflection is None and np.allclose(clear.trajectory, straight)
