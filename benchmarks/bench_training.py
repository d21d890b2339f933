"""Training throughput of the embedded model: gptdriver's Trainer-based SFT against a plain loop.

For each embedded size: tokens/s (non-padding tokens, prompt and answer) of ``train_language_model``
(HF Trainer, length-grouped batches, bf16 autocast where the hardware makes it fast, checkpoints and
evaluations excluded from the timing), and in
the same process a plain PyTorch loop (forward, backward, AdamW) over the same batches, in float32
and with bfloat16 autocast. The ratio Trainer / plain loop (same precision) is the cost of the machinery.

    .venv/bin/python benchmarks/bench_training.py --data runs/highway --steps 20

Previously measured on the 2-core machine: ~4,400 tokens/s for ~3.7 M parameters (4 x 256),
~1,800 for 11 M.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def plain_loop_tokens_per_s(model, batches, autocast: bool) -> float:
    import torch

    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()
    tokens, started = 0, None
    for index, batch in enumerate(batches):
        if index == 1:  # the first step warms up allocators and kernels
            started, tokens = time.perf_counter(), 0
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss = model(**batch).loss
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        tokens += int(batch["attention_mask"].sum())
    return tokens / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--sizes", default="small,medium")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()

    import torch
    from transformers.utils import logging as hf_logging

    from gptdriver.dataset import load_dataset
    from gptdriver.language.prompts import PromptConfig, PromptEncoder
    from gptdriver.planners.lm.embedded import build_embedded_model, embedded_size, parameter_count
    from gptdriver.planners.lm.training import (
        TrainingConfig,
        chat_examples,
        collate,
        tokenize_example,
        train_language_model,
    )

    hf_logging.disable_progress_bar()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, batch {args.batch_size}, {args.steps} steps, data {args.data}")
    print(
        "size    parameters  Trainer tok/s  plain fp32 tok/s  plain bf16-autocast tok/s  Trainer/plain (same precision)"
    )
    for size in args.sizes.split(","):
        with tempfile.TemporaryDirectory() as scratch:
            config = TrainingConfig(
                embedded=embedded_size(size),
                max_steps=args.steps,
                batch_size=args.batch_size,
                reasoning=True,
                evaluations=1,
                eval_frames=1,
            )
            result = train_language_model(args.data, Path(scratch) / "run", config, resume=False)
            trainer_rate = result.metrics["train_tokens_per_second"]
            result_bf16 = bool(config.resolved().bf16)
            from transformers import AutoTokenizer

            tokenizer = AutoTokenizer.from_pretrained(Path(scratch) / "run" / "model")
        encoder = PromptEncoder(PromptConfig(system_variant="short"))
        _, examples, _ = chat_examples(load_dataset(args.data).split("train"), encoder, reasoning=True)
        features = [vars(tokenize_example(tokenizer, e)) for e in examples[: (args.steps + 1) * args.batch_size]]
        features.sort(key=lambda f: len(f["input_ids"]))  # as length-grouped batches
        batches = [
            collate(tokenizer.pad_token_id)(features[i : i + args.batch_size])
            for i in range(0, len(features), args.batch_size)
        ]
        rates = {}
        for autocast in (False, True):
            model = build_embedded_model(embedded_size(size), tokenizer)
            rates[autocast] = plain_loop_tokens_per_s(model, batches, autocast)
        print(
            f"{size:7s} {parameter_count(model) / 1e6:9.2f}M  {trainer_rate:13,.0f}  {rates[False]:16,.0f}  "
            f"{rates[True]:25,.0f}  {trainer_rate / rates[result_bf16]:13.2f}"
        )


if __name__ == "__main__":
    main()
