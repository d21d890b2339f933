"""How fast the embedded language-model planner plans, and what the decoding tricks buy.

For each dtype (float32, and bfloat16 where the CPU has bf16 units) and with/without reasoning:
plans/s and p50/p95 latency per call at batch 1 and batch 32, the valid-output rate, and the
generation efficiency (prompt + answer tokens per second achieved while planning, divided by the
same model's raw forward throughput on a batch of prompts, measured here). The baseline, measured in
the same process on the same prompts: Hugging Face ``generate`` (greedy, KV cache, batch 32,
unconstrained) writing as many tokens as our trajectories hold. Also the peak RSS of the process.

    .venv/bin/python benchmarks/bench_planner.py --data runs/highway --run runs/lm   # a trained run
    .venv/bin/python benchmarks/bench_planner.py --data runs/highway                  # untrained model

Without ``--run`` the default embedded model is built untrained (its tokenizer trained on the data);
speed does not depend on the weights, except that an untrained model never ends its reasoning, so
with reasoning its free-text budget is set to the targets' mean reasoning length. Targets on the
2-core development machine: >= 30 plans/s batched without reasoning, p50 <= 150 ms single frame,
peak RSS <= 1 GiB. Previously measured (3.3 M parameters, float32): 22 plans/s at batch 32 and
319 ms at batch 1 with digit tokens; 29 plans/s and 238 ms without digit splitting.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np

PREVIOUS = {"digits": (22.0, 319.0), "paper": (29.0, 238.0)}  # plans/s at batch 32, ms at batch 1


def percentile_ms(values, q) -> float:
    return 1000 * float(np.percentile(values, q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a dataset directory; its val split is planned")
    parser.add_argument("--run", type=Path, default=None, help="a trained run directory (gptdriver train)")
    parser.add_argument("--frames", type=int, default=64, help="frames planned at batch 32 (batch 1 plans 16)")
    parser.add_argument("--number-split", default="paper", help="untrained model: paper or digits")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=3, help="timings are the best of this many runs")
    parser.add_argument("--dtypes", default="float32,bfloat16", help="bfloat16 only runs where the CPU has bf16 units")
    args = parser.parse_args()

    import torch
    from transformers.utils import logging as hf_logging

    from gptdriver.dataset import load_dataset
    from gptdriver.language.chat import build_chat
    from gptdriver.language.prompts import PromptConfig, PromptEncoder
    from gptdriver.language.reasoning import TRAJECTORY_HEADER
    from gptdriver.planners.lm.embedded import EmbeddedModelConfig, build_embedded_model, parameter_count
    from gptdriver.planners.lm.local_backend import LocalBackend
    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.planners.lm.run import cpu_has_fast_bf16, load_run_model, read_run_config
    from gptdriver.planners.lm.templates import prompt_ids
    from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer

    hf_logging.disable_progress_bar()
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset = load_dataset(args.data)
    frames = dataset.split("val")[: args.frames]
    observations = [f.observation for f in frames]

    if args.run:
        config = read_run_config(args.run)
        model, tokenizer = load_run_model(args.run, config, device="cpu", dtype="float32")
        encoder = PromptEncoder(config.prompt_config(args.run))
        reasoning_budget = None
        source = f"trained run {args.run}"
    else:
        encoder = PromptEncoder(PromptConfig(system_variant="short"))
        examples = [build_chat(f, encoder) for f in dataset.split("train")[:400]]
        tokenizer = train_tokenizer(
            (t for e in examples for t in (e.system, e.user, e.assistant)),
            TokenizerConfig(number_split=args.number_split),
        )
        model = build_embedded_model(EmbeddedModelConfig(), tokenizer).eval()
        thoughts = [e.assistant.split(TRAJECTORY_HEADER)[0] + TRAJECTORY_HEADER for e in examples[:64]]
        reasoning_budget = int(np.mean([len(tokenizer(t, add_special_tokens=False)["input_ids"]) for t in thoughts]))
        source = f"untrained default model, {args.number_split} tokenizer (reasoning budget {reasoning_budget} tokens)"
    print(
        f"{source}: {parameter_count(model) / 1e6:.2f} M parameters, vocabulary {len(tokenizer)}, "
        f"torch threads {torch.get_num_threads()}, {len(frames)} val frames of {args.data}"
    )
    lengths = [len(prompt_ids(tokenizer, _prompt(encoder, o, False))) for o in observations]
    print(f"prompt tokens: mean {np.mean(lengths):.0f}, max {max(lengths)}")

    wanted = args.dtypes.split(",")
    dtypes = [torch.float32] * ("float32" in wanted) + [torch.bfloat16] * ("bfloat16" in wanted and cpu_has_fast_bf16())
    for dtype in dtypes:
        model = model.to(dtype)
        raw = raw_forward_tokens_per_s(model, tokenizer, encoder, observations)
        print(
            f"\n== {str(dtype).removeprefix('torch.')}: raw forward {raw:,.0f} tokens/s (batch 32 x prompts, one pass)"
        )
        baseline = generate_baseline(model, tokenizer, encoder, frames)
        print(
            f"baseline: HF generate, greedy, batch 32, {baseline['tokens']} new tokens: "
            f"{baseline['plans_per_s']:.1f} plans/s"
        )
        print("reasoning  batch  plans/s  p50 ms  p95 ms  valid  tokens/plan  efficiency  vs generate")
        for reasoning in (False, True):
            for batch in (1, 32):
                subset = observations[:16] if batch == 1 else observations
                budget = reasoning_budget if (reasoning and reasoning_budget) else 384
                backend = LocalBackend(model, tokenizer, batch_size=batch, max_new_tokens=budget)
                planner = LanguageModelPlanner(backend, encoder, reasoning=reasoning)
                planner.plan(subset[:batch])  # warm-up: the shared prefix cache, allocator
                # The best of a few repeats: the machine is shared, and other work only adds time.
                best = None
                for _ in range(args.repeats):
                    latencies, plans = [], []
                    started = time.perf_counter()
                    for i in range(0, len(subset), batch):
                        t0 = time.perf_counter()
                        plans += planner.plan(subset[i : i + batch])
                        latencies.append(time.perf_counter() - t0)
                    seconds = time.perf_counter() - started
                    if best is None or seconds < best[0]:
                        best = (seconds, latencies, plans)
                seconds, latencies, plans = best
                tokens = sum(p.prompt_tokens + p.completion_tokens for p in plans)
                rate = len(plans) / seconds
                versus = f"{rate / baseline['plans_per_s']:.2f}x" if batch == 32 and not reasoning else ""
                print(
                    f"{'on' if reasoning else 'off':9s}  {batch:5d}  {rate:7.1f}  {percentile_ms(latencies, 50):6.0f}  "
                    f"{percentile_ms(latencies, 95):6.0f}  {np.mean([p.valid for p in plans]):5.0%}  "
                    f"{np.mean([p.completion_tokens for p in plans]):11.0f}  {tokens / seconds / raw:10.2f}  {versus}"
                )
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS of this process: {peak_mib:.0f} MiB (target <= 1024)")
    split = args.number_split if not args.run else read_run_config(args.run).tokenizer["number_split"]
    previous = PREVIOUS.get(split)
    if previous:
        print(
            f"previously measured ({split} tokens, float32): {previous[0]:.0f} plans/s at batch 32, "
            f"{previous[1]:.0f} ms at batch 1"
        )


def _prompt(encoder, observation, reasoning):
    from gptdriver.language.chat import chat_prompt

    return chat_prompt(observation, encoder, reasoning=reasoning)


def raw_forward_tokens_per_s(model, tokenizer, encoder, observations) -> float:
    """One forward pass over 32 full prompts (no cache, no padding waste: equal-length slices)."""
    import torch

    from gptdriver.planners.lm.templates import prompt_ids

    ids = [prompt_ids(tokenizer, _prompt(encoder, o, False)) for o in observations[:32]]
    width = min(len(i) for i in ids)
    batch = torch.tensor([i[:width] for i in ids])
    best = float("inf")
    with torch.inference_mode():
        for _ in range(3):
            started = time.perf_counter()
            model(input_ids=batch, logits_to_keep=1)
            best = min(best, time.perf_counter() - started)
    return batch.numel() / best


def generate_baseline(model, tokenizer, encoder, frames) -> dict:
    """Hugging Face generate on batch-32 prompts, writing as many tokens as the target answers
    (trajectory only) hold."""
    import torch

    from gptdriver.language.chat import build_chat
    from gptdriver.planners.lm.templates import answer_ids, prompt_ids

    examples = [build_chat(f, encoder, reasoning=False) for f in frames[:32]]
    ids = [prompt_ids(tokenizer, e.prompt()) for e in examples]
    tokens = int(np.mean([len(answer_ids(tokenizer, e.assistant)) for e in examples]))
    width = max(len(i) for i in ids)
    input_ids = torch.full((len(ids), width), tokenizer.pad_token_id)
    mask = torch.zeros((len(ids), width), dtype=torch.long)
    for row, i in enumerate(ids):
        input_ids[row, width - len(i) :] = torch.tensor(i)
        mask[row, width - len(i) :] = 1
    best = float("inf")
    with torch.inference_mode():
        for _ in range(2):
            started = time.perf_counter()
            model.generate(
                input_ids=input_ids,
                attention_mask=mask,
                max_new_tokens=tokens,
                min_new_tokens=tokens,
                do_sample=False,
                pad_token_id=tokenizer.pad_token_id,
            )
            best = min(best, time.perf_counter() - started)
    return {"plans_per_s": len(ids) / best, "tokens": tokens}


if __name__ == "__main__":
    main()
