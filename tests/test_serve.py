"""The planner server: OpenAI-compatible chat completions, /health, batching and fault injection."""

from __future__ import annotations

import socket
import threading

import httpx
import numpy as np
import openai
import pytest

from gptdriver.cli import main
from gptdriver.language.chat import ChatPrompt
from gptdriver.serving.app import create_app
from gptdriver.serving.batching import BatchingBackend
from gptdriver.serving.faults import FaultInjector, malformed, slow, status
from gptdriver.serving.schemas import ObservationModel
from gptdriver.serving.server import ServerThread
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend

MESSAGES = [{"role": "system", "content": "You plan."}, {"role": "user", "content": "Mission Goal: FORWARD"}]


@pytest.fixture
def server():
    fake = FixedAnswerBackend()
    faults = FaultInjector()
    with ServerThread(create_app(fake, model_name="gptdriver-test", faults=faults)) as running:
        running.fake, running.faults = fake, faults
        yield running


def sdk(server: ServerThread) -> openai.OpenAI:
    return openai.OpenAI(base_url=server.base_url + "/v1", api_key="unused", max_retries=0, timeout=10)


def test_health_and_models(server):
    health = httpx.get(server.base_url + "/health").json()
    assert health == {
        "status": "ok",
        "model": "gptdriver-test",
        "backend": "fixed-answer",
        "planner": False,
        "samples": 1,
    }
    assert [m.id for m in sdk(server).models.list().data] == ["gptdriver-test"]


def test_the_openai_sdk_gets_a_chat_completion(server):
    response = sdk(server).chat.completions.create(
        model="gptdriver-test", messages=MESSAGES, max_tokens=300, temperature=0
    )
    assert response.object == "chat.completion" and response.id.startswith("chatcmpl-") and response.created > 0
    assert response.model == "gptdriver-test"
    (choice,) = response.choices
    assert choice.message.role == "assistant" and choice.message.content == FixedAnswerBackend.answer()
    assert choice.finish_reason == "stop"
    assert response.usage.prompt_tokens == 5 and response.usage.total_tokens == 5 + response.usage.completion_tokens
    (asked,) = server.fake.prompts
    assert asked == ChatPrompt(system="You plan.", user="Mission Goal: FORWARD")


def test_reasoning_false_asks_for_the_trajectory_only(server):
    response = sdk(server).chat.completions.create(
        model="gptdriver-test", messages=MESSAGES, extra_body={"reasoning": False}
    )
    assert response.choices[0].message.content == FixedAnswerBackend.answer(reasoning=False)


def test_text_parts_and_several_messages_are_joined(server):
    messages = [
        {"role": "system", "content": [{"type": "text", "text": "You "}, {"type": "text", "text": "plan."}]},
        {"role": "user", "content": "first"},
        {"role": "user", "content": "second"},
    ]
    sdk(server).chat.completions.create(model="gptdriver-test", messages=messages)
    assert server.fake.prompts == [ChatPrompt(system="You plan.", user="first\n\nsecond")]


def test_earlier_turns_become_in_context_exemplars(server):
    messages = [
        MESSAGES[0],
        {"role": "user", "content": "frame a"},
        {"role": "assistant", "content": "answer a"},
        {"role": "user", "content": "frame b"},
    ]
    sdk(server).chat.completions.create(model="gptdriver-test", messages=messages)
    assert server.fake.prompts == [ChatPrompt(system="You plan.", user="frame b", exemplars=(("frame a", "answer a"),))]


@pytest.mark.parametrize(
    "body, message",
    [
        (
            {"model": "gptdriver-test", "messages": [*MESSAGES, {"role": "assistant", "content": "x"}]},
            "last conversation message",
        ),
        (
            {"model": "gptdriver-test", "messages": [MESSAGES[0], {"role": "assistant", "content": "x"}, MESSAGES[1]]},
            "messages[1]: an assistant",
        ),
        (
            {"model": "gptdriver-test", "messages": [*MESSAGES, {"role": "tool", "content": "x"}]},
            "messages[2]: role 'tool'",
        ),
        ({"model": "gptdriver-test", "messages": [MESSAGES[0]]}, "last conversation message"),
        ({"model": "gptdriver-test", "messages": []}, "messages"),
        ({"model": "gptdriver-test"}, "messages: Field required"),
        ({"model": "gptdriver-test", "messages": MESSAGES, "stream": True}, "streaming is not supported"),
        ({"model": "gptdriver-test", "messages": MESSAGES, "n": 2}, "one choice per request"),
        ({"model": "gptdriver-test", "messages": MESSAGES, "temperature": 5}, "temperature"),
    ],
)
def test_bad_requests_get_openai_style_errors(server, body, message):
    response = httpx.post(server.base_url + "/v1/chat/completions", json=body)
    assert response.status_code == 400
    error = response.json()["error"]
    assert message in error["message"] and error["type"] == "invalid_request_error"
    assert server.fake.prompts == []


def test_a_failing_backend_is_a_500_with_its_reason():
    class FailingBackend(FixedAnswerBackend):
        def complete(self, prompts, *, reasoning=True):
            return [c.__class__("", 0, 0, 0.0, error="out of memory") for c in super().complete(prompts)]

    with ServerThread(create_app(FailingBackend(), model_name="m")) as running:
        with pytest.raises(openai.InternalServerError, match="out of memory"):
            sdk(running).chat.completions.create(model="m", messages=MESSAGES)


def test_concurrent_requests_are_batched():
    fake = FixedAnswerBackend(seconds_per_call=0.2)
    app = create_app(fake, model_name="m", max_batch=8)
    with ServerThread(app) as running:
        client = sdk(running)
        answers: list[str] = []

        def ask(i: int) -> None:
            messages = [MESSAGES[0], {"role": "user", "content": f"frame {i}"}]
            answers.append(client.chat.completions.create(model="m", messages=messages).choices[0].message.content)

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=30)
    assert answers == [FixedAnswerBackend.answer()] * 8
    assert sorted(p.user for p in fake.prompts) == sorted(f"frame {i}" for i in range(8))
    # While the model answers the first request, the others wait and go together.
    assert fake.calls < 8 and sum(app.state.batching.batch_sizes) == 8 and max(app.state.batching.batch_sizes) <= 8


def test_the_batcher_keeps_reasoning_flags_apart_and_passes_errors_on():
    fake = FixedAnswerBackend()
    with BatchingBackend(fake, max_batch=4) as batching:
        plain = batching.complete([ChatPrompt("s", "a"), ChatPrompt("s", "b")], reasoning=False)
        assert [c.text for c in plain] == [FixedAnswerBackend.answer(reasoning=False)] * 2

    class Broken(FixedAnswerBackend):
        def complete(self, prompts, *, reasoning=True):
            raise RuntimeError("model crashed")

    with BatchingBackend(Broken()) as batching, pytest.raises(RuntimeError, match="model crashed"):
        batching.complete([ChatPrompt("s", "a")])
    with pytest.raises(RuntimeError, match="not running"):
        batching.complete([ChatPrompt("s", "a")])


def test_faults_are_injected_in_order_then_the_server_is_healthy(server):
    server.faults.add(status(429, retry_after_s=2), status(503), malformed(), slow(0.3))
    url = server.base_url + "/v1/chat/completions"
    body = {"model": "gptdriver-test", "messages": MESSAGES}
    limited = httpx.post(url, json=body)
    assert limited.status_code == 429 and limited.headers["retry-after"] == "2"
    assert limited.json()["error"]["type"] == "rate_limit_error"
    assert httpx.post(url, json=body).status_code == 503
    broken = httpx.post(url, json=body)
    assert broken.status_code == 200
    with pytest.raises(ValueError):
        broken.json()
    with pytest.raises(httpx.ReadTimeout):
        httpx.post(url, json=body, timeout=0.1)
    assert httpx.get(server.base_url + "/health").status_code == 200  # /health takes no faults
    assert httpx.post(url, json=body).json()["choices"][0]["message"]["content"] == FixedAnswerBackend.answer()
    assert server.faults.pending() == 0 and len(server.faults.injected) == 4


def test_fault_plans_parse_from_text():
    plan = FaultInjector.parse("status:429:1.5, status:500,slow:2,malformed")
    assert [plan.take() for _ in range(5)] == [status(429, 1.5), status(500), slow(2.0), malformed(), None]
    for bad in ("status:200", "slow", "slow:-1", "boom", "status:abc", "malformed:1"):
        with pytest.raises(Exception, match="expected slow:SECONDS"):
            FaultInjector.parse(bad)


def test_observations_round_trip_through_json():
    frame = make_frame(objects=[{"xy": (3.0, 12.0), "velocity": (0.0, 2.0)}, {"category": "pedestrian", "xy": (-4, 6)}])
    model = ObservationModel.from_observation(frame.observation)
    back = ObservationModel.model_validate_json(model.model_dump_json()).to_observation()
    original = frame.observation
    assert (back.token, back.scene_id, back.command) == (original.token, original.scene_id, original.command)
    np.testing.assert_array_equal(back.ego.history, original.ego.history)
    np.testing.assert_array_equal(back.objects.boxes, original.objects.boxes)
    np.testing.assert_array_equal(back.objects.predicted_mask, original.objects.predicted_mask)
    assert back.objects.categories == original.objects.categories
    empty = ObservationModel.from_observation(make_frame().observation).model_dump()
    empty["objects"] = {}
    assert len(ObservationModel.model_validate(empty).to_observation().objects) == 0


def test_the_serve_command_refuses_bad_input(tmp_path, capsys):
    assert main(["serve", "--model", str(tmp_path / "missing"), "--port", "0"]) == 1
    assert "missing: no such run directory" in capsys.readouterr().err
    assert main(["serve", "--model", str(tmp_path), "--port", "0", "--faults", "boom"]) == 1
    assert "expected slow:SECONDS" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", "--model", str(tmp_path / "missing"), "--port", str(port)]) == 1
        err = capsys.readouterr().err
    assert f"cannot serve on 127.0.0.1:{port}" in err and "Traceback" not in err
