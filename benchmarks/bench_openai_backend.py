"""Throughput of the OpenAI backend against our own server on loopback, by client concurrency.

    .venv/bin/python benchmarks/bench_openai_backend.py [--prompts 64] [--concurrency 1 8]
        [--seconds-per-call 0.02] [--seconds-per-prompt 0.002] [--run RUNS/MODEL]

Serves either the fixed-answer test double, which takes ``seconds-per-call`` + ``seconds-per-prompt``
x batch size per model call (a batched model's cost shape), or a real language-planner run
(``--run``), then sends the same prompts through :class:`OpenAIBackend` at each concurrency and
prints requests per second, mean latency and the server's batch sizes. Ratios are against the first
concurrency, measured in the same process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gptdriver.language.chat import ChatPrompt
from gptdriver.planners.lm.openai_backend import OpenAIBackend
from gptdriver.serving.app import create_app
from gptdriver.serving.server import ServerThread
from gptdriver.testing.fake_backend import FixedAnswerBackend


def bench_prompts(n: int, app) -> list[ChatPrompt]:
    """Distinct prompts: the served planner's own prompts for hand-made frames, or short texts for
    the test double."""
    planner = app.state.planner
    if planner is None:
        return [ChatPrompt("You plan.", f"frame {i}") for i in range(n)]
    from gptdriver.language.chat import chat_prompt
    from gptdriver.testing import make_frame

    return [
        chat_prompt(make_frame(f"f{i}", speed=3.0 + 0.1 * i).observation, planner.encoder, reasoning=planner.reasoning)
        for i in range(n)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompts", type=int, default=64)
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--seconds-per-call", type=float, default=0.02)
    parser.add_argument("--seconds-per-prompt", type=float, default=0.002)
    parser.add_argument("--max-batch", type=int, default=8)
    parser.add_argument("--run", default=None, help="Serve this language-planner run instead of the test double.")
    args = parser.parse_args()

    if args.run is None:
        app = create_app(
            FixedAnswerBackend(args.seconds_per_call, args.seconds_per_prompt),
            model_name="bench",
            max_batch=args.max_batch,
        )
        served = (
            f"test double ({args.seconds_per_call * 1e3:g} ms per call + "
            f"{args.seconds_per_prompt * 1e3:g} ms per prompt)"
        )
    else:
        from gptdriver.serving.runs import app_for_run

        app = app_for_run(args.run, max_batch=args.max_batch)
        served = args.run
    prompts = bench_prompts(args.prompts, app)
    print(f"{args.prompts} prompts against {served}, server max batch {args.max_batch}")
    baseline = None
    with ServerThread(app) as server:
        for concurrency in args.concurrency:
            sizes = app.state.batching.batch_sizes
            sizes.clear()
            backend = OpenAIBackend(
                app.state.model_name, base_url=server.base_url + "/v1", max_concurrency=concurrency, timeout=600
            )
            backend.complete(prompts[:2])  # warm the connection and the model
            sizes.clear()
            batch = prompts  # no ledger file: every prompt is requested at every concurrency
            started = time.perf_counter()
            completions = backend.complete(batch)
            elapsed = time.perf_counter() - started
            failed = sum(c.error is not None for c in completions)
            rate = len(batch) / elapsed
            baseline = baseline or rate
            print(
                f"concurrency {concurrency:3d}: {rate:8.1f} requests/s ({rate / baseline:4.1f}x), "
                f"mean latency {np.mean([c.latency_s for c in completions]) * 1e3:7.1f} ms, "
                f"mean server batch {np.mean(sizes):4.1f}, {failed} failed"
            )


if __name__ == "__main__":
    main()
