"""A bounded loopback load on the planner server: mixed valid, malformed and oversized requests.

    .venv/bin/python benchmarks/bench_server_load.py [--requests 1000] [--concurrency 16]
        [--valid-share 0.3] [--oversized-share 0.03] [--run embedded|RUN] [--time-limit-s 600]

Serves the fixed-answer test double (default; the server's own cost) or a language-planner run
(``--run``) on 127.0.0.1 in this process, then sends ``--requests`` requests, ``--concurrency`` at
a time, drawn with a fixed seed from three kinds:

* valid: chat completions and ``/v1/plan`` observations the model answers;
* malformed: JSON nested 200,000 deep, 5,000-digit integers, NaN, broken UTF-8, cut-off bodies,
  wrong types, an unknown model, observations with 1e308 coordinates or 257 objects;
* oversized: a 5 MB user message (400 context_length_exceeded), a 9 MB body and 100,000 objects (413).

It prints the latency p50 and p95 of each kind, the count of 5xx answers and of answers with
another status than the one expected, and the resident memory (RSS, of this process: the server
and the client) at the start (after one request of each kind), in the middle and at the end. It
stops sending at ``--time-limit-s``. Loopback only: it never binds another address.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """This process's resident memory, MB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@dataclass(frozen=True)
class Request:
    kind: str  # valid, malformed or oversized
    name: str
    path: str
    body: bytes
    expected: int  # the status the server should answer


def requests_of(model: str, observation: dict) -> list[Request]:
    """One request of every case."""

    def chat(content, model_name=model, **extra) -> bytes:
        return json.dumps({"model": model_name, "messages": [{"role": "user", "content": content}], **extra}).encode()

    def plan(**changes) -> bytes:
        body = json.loads(json.dumps(observation))
        for key, value in changes.items():
            target = body
            *parents, last = key.split(".")
            for part in parents:
                target = target[int(part)] if part.isdigit() else target[part]
            target[int(last) if last.isdigit() else last] = value
        return json.dumps({"observation": body}).encode()

    many = json.loads(json.dumps(observation))
    many_objects = {key: value * 100_000 for key, value in many["objects"].items()}
    cap = {key: value * 257 for key, value in many["objects"].items()}
    deep = b"[" * 200_000 + b"]" * 200_000
    return [
        Request("valid", "chat", "/v1/chat/completions", chat("Mission Goal: FORWARD"), 200),
        Request("valid", "plan", "/v1/plan", plan(), 200),
        Request("malformed", "deep chat", "/v1/chat/completions", deep, 400),
        Request("malformed", "deep plan", "/v1/plan", deep, 400),
        Request(
            "malformed",
            "5000-digit integer",
            "/v1/chat/completions",
            b'{"model": "m", "max_tokens": ' + b"9" * 5000 + b"}",
            400,
        ),
        Request(
            "malformed",
            "NaN temperature",
            "/v1/chat/completions",
            chat("x", temperature=0.5).replace(b"0.5", b"NaN"),
            400,
        ),
        Request("malformed", "broken UTF-8", "/v1/chat/completions", b'{"model": "\xff\xfe"}', 400),
        Request("malformed", "cut-off body", "/v1/chat/completions", chat("Mission Goal")[:30], 400),
        Request("malformed", "content as a number", "/v1/chat/completions", chat(3), 400),
        Request("malformed", "unknown model", "/v1/chat/completions", chat("x", model_name="gpt-4o"), 404),
        Request(
            "malformed",
            "tool role",
            "/v1/chat/completions",
            json.dumps({"model": model, "messages": [{"role": "tool", "content": "x"}]}).encode(),
            400,
        ),
        Request("malformed", "1e308 history", "/v1/plan", plan(**{"ego.history.1.1": 1e308}), 422),
        Request("malformed", "boolean velocity", "/v1/plan", plan(**{"ego.velocity.0": True}), 422),
        Request("malformed", "257 objects", "/v1/plan", plan(**{"objects": cap}), 422),
        Request("oversized", "5 MB message", "/v1/chat/completions", chat("car " * 1_250_000), 400),
        Request("oversized", "9 MB body", "/v1/chat/completions", chat("x" * (9 << 20)), 413),
        Request("oversized", "100,000 objects", "/v1/plan", plan(**{"objects": many_objects}), 413),
    ]


def draw(cases: list[Request], count: int, valid_share: float, oversized_share: float, seed: int) -> list[Request]:
    rng = random.Random(seed)
    by_kind = {kind: [c for c in cases if c.kind == kind] for kind in ("valid", "malformed", "oversized")}
    drawn = []
    for _ in range(count):
        roll = rng.random()
        kind = "valid" if roll < valid_share else "oversized" if roll < valid_share + oversized_share else "malformed"
        drawn.append(rng.choice(by_kind[kind]))
    return drawn


async def send_all(base_url: str, requests: list[Request], concurrency: int, deadline: float, on_half) -> list:
    import httpx

    results: list[tuple[Request, int, float]] = []
    queue: asyncio.Queue = asyncio.Queue()
    for index, request in enumerate(requests):
        queue.put_nowait((index, request))
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base_url, timeout=300, limits=limits) as client:

        async def worker() -> None:
            while not queue.empty() and time.monotonic() < deadline:
                index, request = queue.get_nowait()
                started = time.perf_counter()
                try:
                    response = await client.post(
                        request.path, content=request.body, headers={"content-type": "application/json"}
                    )
                    status = response.status_code
                except httpx.HTTPError:
                    status = -1  # the connection failed: counted as a wrong answer
                results.append((request, status, time.perf_counter() - started))
                if len(results) == len(requests) // 2:
                    on_half()

        await asyncio.gather(*(worker() for _ in range(concurrency)))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=1000)
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--valid-share", type=float, default=0.3)
    parser.add_argument("--oversized-share", type=float, default=0.03)
    parser.add_argument(
        "--run", default=None, help="Serve this language-planner run (or 'embedded') instead of the test double."
    )
    parser.add_argument("--time-limit-s", type=float, default=600.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.serving.app import create_app
    from gptdriver.serving.context import PromptBudget
    from gptdriver.serving.runs import app_for_run
    from gptdriver.serving.schemas import ObservationModel
    from gptdriver.serving.server import ServerThread
    from gptdriver.testing import make_frame
    from gptdriver.testing.fake_backend import FixedAnswerBackend

    if args.run is None:
        # A 4,096-token context (words for tokens) stands in for a model's.
        budget = PromptBudget(
            4096, lambda prompt: sum(len(m["content"].split()) for m in prompt.messages()), max_token_bytes=16
        )
        app = create_app(
            FixedAnswerBackend(),
            model_name="bench",
            planner_factory=lambda b: LanguageModelPlanner(b),
            prompt_budget=budget,
        )
        model = "bench"
    else:
        app = app_for_run(args.run)
        model = app.state.model_name
    observation = ObservationModel.from_observation(make_frame(objects=[{"xy": (2.0, 12.0)}]).observation).model_dump(
        mode="json"
    )
    cases = requests_of(model, observation)
    memory = {"before": rss_mb()}
    with ServerThread(app) as server:
        deadline = time.monotonic() + args.time_limit_s
        warm = asyncio.run(send_all(server.base_url, cases, 1, deadline, lambda: None))
        memory["start"] = rss_mb()
        load = draw(cases, args.requests, args.valid_share, args.oversized_share, args.seed)
        started = time.perf_counter()
        results = asyncio.run(
            send_all(server.base_url, load, args.concurrency, deadline, lambda: memory.update(middle=rss_mb()))
        )
        seconds = time.perf_counter() - started
        memory["end"] = rss_mb()

    wrong = [(r.name, status) for r, status, _ in warm + results if status != r.expected]
    print(
        f"{len(results)} of {len(load)} requests in {seconds:.1f} s at concurrency {args.concurrency} "
        f"({'test double' if args.run is None else args.run}); {len(results) / seconds:.0f} requests/s"
    )
    for kind in ("valid", "malformed", "oversized"):
        latencies = np.array([latency for r, _, latency in results if r.kind == kind])
        if len(latencies):
            print(
                f"  {kind:9s} {len(latencies):4d} requests: p50 {1000 * np.percentile(latencies, 50):7.1f} ms, "
                f"p95 {1000 * np.percentile(latencies, 95):7.1f} ms"
            )
    print(
        f"5xx answers: {sum(1 for _, status, _ in warm + results if status >= 500)}; "
        f"answers other than expected: {len(wrong)}" + (f" (e.g. {sorted(set(wrong))[:5]})" if wrong else "")
    )
    growth = 100 * (memory["end"] - memory["start"]) / memory["start"]
    print(
        f"RSS MB: before {memory['before']:.0f}, start {memory['start']:.0f}, "
        f"middle {memory.get('middle', float('nan')):.0f}, "
        f"end {memory['end']:.0f} (growth start -> end {growth:+.1f} %)"
    )


if __name__ == "__main__":
    main()
