"""The server under hostile and unlucky requests: OpenAI's and vLLM's error codes, bounds on what it
reads, a bearer key, and never a 500 for the client's mistake (issue 24)."""

from __future__ import annotations

import json
import time

import httpx
import openai
import pytest
from hypothesis import HealthCheck, given, settings

from gptdriver.cli import main
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.serving.app import create_app
from gptdriver.serving.context import PromptBudget
from gptdriver.serving.schemas import MAX_OBJECTS, ObservationModel
from gptdriver.serving.server import ServerThread, is_loopback
from gptdriver.testing import make_frame
from gptdriver.testing.fake_backend import FixedAnswerBackend
from hostile_json import MALFORMED_DOCUMENTS, WRONG_TOP_LEVEL, hostile_json

MODEL = "gptdriver-test"
MESSAGES = [{"role": "system", "content": "You plan."}, {"role": "user", "content": "Mission Goal: FORWARD"}]
KEY = "sk-serve-test-key"
# Words stand for tokens here: the prompt above is 5.
WORD_BUDGET = PromptBudget(
    max_prompt_tokens=50,
    count_tokens=lambda p: sum(len(m["content"].split()) for m in p.messages()),
    max_token_bytes=16,
)


def _server(**options):
    fake = FixedAnswerBackend()
    app = create_app(
        fake,
        model_name=MODEL,
        planner_factory=lambda backend: LanguageModelPlanner(backend),
        prompt_budget=WORD_BUDGET,
        **options,
    )
    running = ServerThread(app).__enter__()
    running.fake = fake
    return running


@pytest.fixture(scope="module")
def server():
    running = _server()
    yield running
    running.__exit__(None, None, None)


@pytest.fixture(scope="module")
def keyed():
    running = _server(api_key=KEY)
    yield running
    running.__exit__(None, None, None)


def _observation(**changes) -> dict:
    body = ObservationModel.from_observation(make_frame(objects=[{"xy": (2.0, 10.0)}]).observation).model_dump(
        mode="json"
    )
    for path, value in changes.items():
        target = body
        *parents, last = path.split(".")
        for part in parents:
            target = target[int(part)] if part.isdigit() else target[part]
        target[int(last) if last.isdigit() else last] = value
    return {"observation": body}


def post(server, path: str, content: bytes | None = None, json_body=None, headers=None) -> httpx.Response:
    headers = {"content-type": "application/json", **(headers or {})}
    data = json.dumps(json_body).encode() if json_body is not None else content
    return httpx.post(server.base_url + path, content=data, headers=headers, timeout=30)


def assert_error(response: httpx.Response, status: int, code=None, needle: str | None = None) -> None:
    assert response.status_code == status, (response.status_code, response.text[:300])
    error = response.json()["error"]
    assert set(error) == {"message", "type", "param", "code"} and error["type"] == "invalid_request_error"
    if code is not None:
        assert error["code"] == code, error
    if needle is not None:
        assert needle in error["message"], error


def test_an_unknown_model_is_404_model_not_found(server):
    client = openai.OpenAI(base_url=server.base_url + "/v1", api_key="x", max_retries=0)
    with pytest.raises(openai.NotFoundError) as raised:
        client.chat.completions.create(model="gpt-4o", messages=MESSAGES)
    assert raised.value.code == "model_not_found" and MODEL in raised.value.message
    assert client.chat.completions.create(model=MODEL, messages=MESSAGES).choices[0].message.content


@pytest.mark.parametrize("words, kind", [(51, "tokens"), (60_000, "bytes"), (1_250_000, "bytes")])  # the last: 5 MB
def test_a_too_long_prompt_is_400_context_length_exceeded_before_any_decoding(server, words, kind):
    asked = len(server.fake.prompts)
    started = time.perf_counter()
    body = {"model": MODEL, "messages": [MESSAGES[0], {"role": "user", "content": " ".join(["car"] * words)}]}
    response = post(server, "/v1/chat/completions", json_body=body)
    assert_error(response, 400, "context_length_exceeded", "maximum context length is 50")
    assert kind in response.json()["error"]["message"]
    assert len(server.fake.prompts) == asked and time.perf_counter() - started < 5


def test_a_body_over_the_limit_is_413_before_it_is_read(server):
    huge = (
        b'{"model": "' + MODEL.encode() + b'", "messages": [{"role": "user", "content": "' + b"x" * (9 << 20) + b'"}]}'
    )
    started = time.perf_counter()
    assert_error(post(server, "/v1/chat/completions", huge), 413, "request_too_large")
    assert time.perf_counter() - started < 10


@pytest.mark.parametrize("path", ["/v1/chat/completions", "/v1/plan"])
@pytest.mark.parametrize("name", {**MALFORMED_DOCUMENTS, **WRONG_TOP_LEVEL})
def test_hostile_json_bodies_are_client_errors_never_500(server, path, name):
    document = {**MALFORMED_DOCUMENTS, **WRONG_TOP_LEVEL}[name]
    response = post(server, path, document)
    assert 400 <= response.status_code < 500 and response.status_code != 404, (
        response.status_code,
        response.text[:200],
    )
    assert "error" in response.json()


@pytest.mark.slow  # hundreds of generated requests
@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(document=hostile_json())
def test_generated_hostile_bodies_never_get_a_5xx(server, document):
    for path in ("/v1/chat/completions", "/v1/plan"):
        response = post(server, path, document)
        assert 400 <= response.status_code < 500, (path, document[:100], response.status_code, response.text[:200])


BAD_OBSERVATIONS = {
    "1e308 history": ({"observation.ego.history.1.1": 1e308}, "ego.history"),
    "a history 10.001 km away": ({"observation.ego.history.0.1": -10001.0}, "ego.history"),
    "a boolean velocity": ({"observation.ego.velocity.0": True}, "ego.velocity"),
    "a string yaw rate": ({"observation.ego.yaw_rate": "0.1"}, "ego.yaw_rate"),
    "a 1e300 box": ({"observation.objects.boxes.0.0": 1e300}, "objects.boxes"),
    "a huge predicted future": ({"observation.objects.predicted_future.0.5.1": -1e20}, "objects.predicted_future"),
    "a history of the wrong shape": ({"observation.ego.history": [[0.0, 0.0]] * 3}, "ego.history"),
    "an unknown command": ({"observation.command": "BACKWARDS"}, "command"),
    "rows of 100 numbers": ({"observation.ego.velocity": [1.0] * 100}, "ego.velocity"),
    "a 10,000-character token": ({"observation.token": "t" * 10_000}, "token"),
}


@pytest.mark.parametrize("name", BAD_OBSERVATIONS)
def test_observations_out_of_bounds_are_422_naming_the_field(server, name):
    changes, field = BAD_OBSERVATIONS[name]
    body = _observation(**{key.removeprefix("observation."): value for key, value in changes.items()})
    assert_error(post(server, "/v1/plan", json_body=body), 422, needle=field)


@pytest.mark.parametrize("count", [MAX_OBJECTS + 1, 100_000])
def test_too_many_objects_are_refused_quickly(server, count):
    body = _observation()
    objects = body["observation"]["objects"]
    for key in objects:
        objects[key] = objects[key] * count
    started = time.perf_counter()
    response = post(server, "/v1/plan", json_body=body)
    if count == MAX_OBJECTS + 1:
        assert_error(response, 422, needle=f"at most {MAX_OBJECTS}")
    else:  # 100,000 objects are megabytes: refused before they are read
        assert_error(response, 413, "request_too_large")
    assert time.perf_counter() - started < 5
    assert post(server, "/v1/plan", json_body=_observation()).status_code == 200


def test_the_docs_state_the_caps(server):
    description = httpx.get(server.base_url + "/openapi.json").json()["info"]["description"]
    assert f"at most {MAX_OBJECTS} objects" in description and "10000" in description and "413" in description


def test_an_api_key_is_required_as_a_bearer_token(keyed):
    body = {"model": MODEL, "messages": MESSAGES}
    assert_error(post(keyed, "/v1/chat/completions", json_body=body), 401, "invalid_api_key")
    assert_error(post(keyed, "/v1/chat/completions", json_body=body, headers={"authorization": "Bearer wrong"}), 401)
    assert_error(post(keyed, "/v1/plan", json_body=_observation(), headers={"authorization": KEY}), 401)
    assert httpx.get(keyed.base_url + "/health").status_code == 200
    client = openai.OpenAI(base_url=keyed.base_url + "/v1", api_key=KEY, max_retries=0)
    assert client.chat.completions.create(model=MODEL, messages=MESSAGES).choices[0].message.content
    assert [m.id for m in client.models.list().data] == [MODEL]
    with pytest.raises(openai.AuthenticationError):
        openai.OpenAI(base_url=keyed.base_url + "/v1", api_key="nope", max_retries=0).models.list()


def test_loopback_addresses():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.2", "example.org"))


def test_serving_beyond_loopback_without_a_key_warns(monkeypatch, capsys):
    from gptdriver.errors import GptDriverError
    from gptdriver.serving import runs

    def stop(*args, **kwargs):
        raise GptDriverError("stopped before loading")

    monkeypatch.setattr(runs, "app_for_run", stop)
    monkeypatch.delenv("GPTDRIVER_API_KEY", raising=False)
    assert main(["serve", "--model", "embedded", "--host", "0.0.0.0", "--port", "0"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("warning: serving on 0.0.0.0 without --api-key") and "GPTDRIVER_API_KEY" in err
    monkeypatch.setenv("GPTDRIVER_API_KEY", "k")
    assert main(["serve", "--model", "embedded", "--host", "0.0.0.0", "--port", "0"]) == 1
    assert "warning" not in capsys.readouterr().err
    monkeypatch.delenv("GPTDRIVER_API_KEY")
    assert main(["serve", "--model", "embedded", "--port", "0"]) == 1
    assert "warning" not in capsys.readouterr().err
