"""Serving a real local model (a tiny, untrained embedded one): /v1/plan, and planning through the
OpenAI backend against our server gives what planning locally gives."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from gptdriver.dataset.predictions import reflection_record
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.planners.lm.openai_backend import OpenAIBackend
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.serving.app import create_app
from gptdriver.serving.runs import app_for_run
from gptdriver.serving.schemas import ObservationModel
from gptdriver.serving.server import ServerThread
from lm_support import TINY_MODEL, TINY_WORD_VOCAB, corpus, decoding_config, varied_frames

pytestmark = pytest.mark.slow  # builds a model and decodes with it on the CPU

FRAMES = varied_frames(4, seed=1)


@pytest.fixture(scope="module")
def local_planner() -> LanguageModelPlanner:
    from gptdriver.planners.lm.embedded import build_embedded_model
    from gptdriver.planners.lm.local_backend import LocalBackend
    from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer

    tokenizer = train_tokenizer(corpus(FRAMES, reasoning=False), TokenizerConfig(word_vocab_size=TINY_WORD_VOCAB))
    model = build_embedded_model(TINY_MODEL, tokenizer, seed=0).eval()
    backend = LocalBackend(model, tokenizer, decoding_config(max_new_tokens=8, batch_size=4), name="local:tiny")
    return LanguageModelPlanner(backend, PromptEncoder(PromptConfig(system_variant="short")), reasoning=False)


@pytest.fixture(scope="module")
def server(local_planner):
    def around(backend):
        return LanguageModelPlanner(backend, local_planner.encoder, reasoning=local_planner.reasoning)

    app = create_app(
        local_planner.backend, planner_factory=around, model_name="tiny", default_reasoning=local_planner.reasoning
    )
    with ServerThread(app) as running:
        yield running


def test_plan_endpoint_answers_the_planners_trajectory(server, local_planner):
    frame = FRAMES[0]
    body = {"observation": ObservationModel.from_observation(frame.observation).model_dump(mode="json")}
    answer = httpx.post(server.base_url + "/v1/plan", json=body, timeout=120).json()
    (expected,) = local_planner.plan([frame.observation])
    assert answer["token"] == frame.token and answer["valid"] is True  # constrained decoding always parses
    np.testing.assert_allclose(np.array(answer["trajectory"]), expected.trajectory)
    assert answer["text"] == expected.text and answer["prompt_tokens"] == expected.prompt_tokens
    assert answer["reflection"] == (None if expected.reflection is None else reflection_record(expected.reflection))
    assert httpx.get(server.base_url + "/health").json()["planner"] is True


def test_a_bad_observation_is_a_422_naming_the_field(server):
    body = {"observation": ObservationModel.from_observation(FRAMES[0].observation).model_dump(mode="json")}
    body["observation"]["ego"]["history"] = [[0.0, 0.0]] * 3
    response = httpx.post(server.base_url + "/v1/plan", json=body, timeout=30)
    assert response.status_code == 422 and "ego.history" in response.json()["error"]["message"]
    body["observation"]["command"] = "BACKWARDS"
    response = httpx.post(server.base_url + "/v1/plan", json=body, timeout=30)
    assert response.status_code == 422 and "command" in response.json()["error"]["message"]


def test_planning_through_the_openai_backend_matches_planning_locally(server, local_planner):
    remote = LanguageModelPlanner(
        OpenAIBackend("tiny", base_url=server.base_url + "/v1", max_concurrency=4, timeout=120),
        local_planner.encoder,
        reasoning=local_planner.reasoning,
    )
    observations = [frame.observation for frame in FRAMES]
    over_http = remote.plan(observations)
    at_home = local_planner.plan(observations)
    assert [p.text for p in over_http] == [p.text for p in at_home]
    assert all(p.valid for p in over_http)
    for a, b in zip(over_http, at_home):
        np.testing.assert_allclose(a.trajectory, b.trajectory)


@pytest.fixture(scope="module")
def run_dir(local_planner, tmp_path_factory):
    """A run directory as 'gptdriver train' leaves it, holding the tiny model."""
    from gptdriver.planners.lm.run import MODEL_DIR, RunConfig, prompt_to_dict, write_run_config

    run = tmp_path_factory.mktemp("runs") / "tiny-run"
    backend = local_planner.backend
    backend.model.save_pretrained(run / MODEL_DIR)
    backend.tokenizer.save_pretrained(run / MODEL_DIR)
    config = RunConfig(
        model="embedded", reasoning=False, prompt=prompt_to_dict(local_planner.encoder.config), status="done"
    )
    write_run_config(run, config)
    return run


def test_a_run_directory_is_served_under_its_name(run_dir, local_planner):
    frame = FRAMES[1]
    with ServerThread(app_for_run(run_dir)) as running:
        assert httpx.get(running.base_url + "/health").json()["model"] == "tiny-run"
        body = {"observation": ObservationModel.from_observation(frame.observation).model_dump(mode="json")}
        answer = httpx.post(running.base_url + "/v1/plan", json=body, timeout=120).json()
    (expected,) = local_planner.plan([frame.observation])
    assert answer["text"] == expected.text


def test_a_sampling_server_answers_the_median_of_its_samples(run_dir):
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.spec import load_language_planner

    sampling = DecodingConfig(samples=3, temperature=0.6, seed=4)
    observation = FRAMES[2].observation
    body = {"observation": ObservationModel.from_observation(observation).model_dump(mode="json")}
    with ServerThread(app_for_run(run_dir, decoding=sampling)) as running:
        assert httpx.get(running.base_url + "/health").json()["samples"] == 3
        answer = httpx.post(running.base_url + "/v1/plan", json=body, timeout=120).json()
    (sampled,) = load_language_planner(run_dir, sampling).plan([observation])
    (greedy,) = load_language_planner(run_dir).plan([observation])
    np.testing.assert_allclose(np.array(answer["trajectory"]), sampled.trajectory)
    assert answer["text"] == sampled.text != greedy.text  # it sampled, and did not fall back to greedy


def test_serve_refuses_bad_sampling_settings_in_one_line_before_loading(capsys):
    from gptdriver.cli import main

    assert main(["serve", "--model", "embedded", "--samples", "2", "--temperature", "0", "--port", "0"]) == 1
    captured = capsys.readouterr()
    assert "temperature must be positive" in captured.err and "Traceback" not in captured.err
    assert "loading" not in captured.out


def test_the_serve_command_serves_injects_faults_and_stops_on_ctrl_c(run_dir):
    environment = {**os.environ, "GPTDRIVER_SERVE_FAULTS": "status:503"}
    command = [sys.executable, "-m", "gptdriver", "serve", "--model", str(run_dir), "--port", "0"]
    server = subprocess.Popen(command, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        url = None
        while url is None:
            line = server.stdout.readline()
            assert line or server.poll() is None, f"serve ended: {server.stderr.read()}"
            assert time.monotonic() < deadline, "serve did not come up"
            if line.startswith("serving "):
                url = line.split(" on ")[1].split()[0]
        while True:  # uvicorn starts listening just after the line is printed
            try:
                httpx.get(url.removesuffix("/v1") + "/health", timeout=5)
                break
            except httpx.ConnectError:
                assert time.monotonic() < deadline, "serve did not answer"
                time.sleep(0.1)
        messages = [{"role": "system", "content": "You plan."}, {"role": "user", "content": "Mission Goal: FORWARD"}]
        body = {"model": "tiny-run", "messages": messages}
        assert httpx.post(url + "/chat/completions", json=body, timeout=60).status_code == 503  # injected
        answer = httpx.post(url + "/chat/completions", json=body, timeout=60).json()
        assert answer["model"] == "tiny-run" and answer["choices"][0]["message"]["content"]
        server.send_signal(signal.SIGINT)
        _, errors = server.communicate(timeout=30)
        assert server.returncode == 0  # stopping a server is its normal end
        assert "Traceback" not in errors
    finally:
        if server.poll() is None:
            server.kill()
            server.communicate(timeout=10)


def test_a_prompt_too_long_for_the_model_is_400_before_decoding(local_planner):
    from gptdriver.language.chat import ChatPrompt
    from gptdriver.planners.lm.templates import prompt_ids
    from gptdriver.serving.context import local_prompt_budget

    backend = local_planner.backend
    budget = local_prompt_budget(backend)
    assert budget is not None and budget.max_prompt_tokens == backend.max_positions() - 128 - 1
    fitting = ChatPrompt(system="You plan.", user="car " * 5)
    assert budget.problem(fitting) is None and budget.count_tokens(fitting) == len(
        prompt_ids(backend.tokenizer, fitting)
    )
    app = create_app(backend, model_name="tiny", prompt_budget=budget)
    with ServerThread(app) as running:
        for words in (budget.max_prompt_tokens, 1_000_000):  # just over, by count; far over, by size alone
            body = {"model": "tiny", "messages": [{"role": "user", "content": "car " * words}]}
            response = httpx.post(running.base_url + "/v1/chat/completions", json=body, timeout=60)
            assert response.status_code == 400 and response.json()["error"]["code"] == "context_length_exceeded"
        assert app.state.batching.batch_sizes == []  # the model was never asked
