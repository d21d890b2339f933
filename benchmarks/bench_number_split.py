"""Which number tokenization plans better: the paper's ("23.17" -> "23" "." "17") or one digit per token?

Trains one embedded model per split on the same frames for the same number of epochs (a wall-clock
cap keeps it bounded; the learning-rate schedule spans the epochs), then plans
the same validation frames with and without constrained decoding, and prints per split: tokens per
target trajectory, epochs reached, validation L2 (ST-P3 style average over 1/2/3 s, invalid frames
filled with constant velocity as evaluation does), valid-output rates with and without constraints
for the trained model and for the same model untrained, and plans/s. A constant-velocity row gives
the floor every planner must beat.

    .venv/bin/python benchmarks/bench_number_split.py --data runs/highway --epochs 4 --out runs/bench-split

Reruns reuse finished runs in ``--out`` (delete it to start over).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def valid_rate(plans) -> float:
    return float(np.mean([p.valid for p in plans]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a dataset directory (gptdriver simulate)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-number-split"))
    parser.add_argument("--epochs", type=float, default=4.0)
    parser.add_argument("--minutes", type=float, default=20.0, help="wall-clock cap on training, per split")
    parser.add_argument("--fraction", type=float, default=1.0, help="share of train scenes")
    parser.add_argument("--val-frames", type=int, default=96)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import torch
    from transformers.utils import logging as hf_logging

    from gptdriver.dataset import load_dataset
    from gptdriver.evaluation.evaluate import evaluate_plans
    from gptdriver.language.chat import build_chat
    from gptdriver.language.prompts import PromptConfig, PromptEncoder
    from gptdriver.planners.baselines import ConstantVelocityPlanner
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.lm.embedded import EmbeddedModelConfig, build_embedded_model
    from gptdriver.planners.lm.local_backend import LocalBackend
    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.planners.lm.training import TrainingConfig, train_language_model
    from gptdriver.planners.spec import load_language_planner

    hf_logging.disable_progress_bar()
    if args.threads:
        torch.set_num_threads(args.threads)
    val = load_dataset(args.data).split("val")[: args.val_frames]
    observations = [f.observation for f in val]
    encoder = PromptEncoder(PromptConfig(system_variant="short"))

    def l2(plans) -> float:
        return evaluate_plans(val, {p.token: p for p in plans}, convention="stp3").overall.l2["avg"]

    rows = {"constant-velocity": {"l2": l2(ConstantVelocityPlanner().plan(observations))}}
    for split in ("paper", "digits"):
        run_dir = args.out / split
        config = TrainingConfig(
            number_split=split,
            reasoning=False,
            epochs=args.epochs,
            max_minutes=args.minutes,
            seed=args.seed,
            fraction=args.fraction,
            evaluations=4,
            eval_frames=8,
        )
        if not (run_dir / "metrics.json").exists():
            train_language_model(args.data, run_dir, config, resume=False)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        row = {
            "epochs": metrics["epochs"],
            "train_minutes": metrics["train_seconds"] / 60,
            "train_tokens_per_s": metrics["train_tokens_per_second"],
        }
        for constrained in (True, False):
            planner = load_language_planner(
                run_dir, DecodingConfig(batch_size=32, constrained=constrained, max_new_tokens=160)
            )
            started = time.perf_counter()
            plans = planner.plan(observations)
            seconds = time.perf_counter() - started
            key = "constrained" if constrained else "free"
            row[f"valid_{key}"] = valid_rate(plans)
            row[f"l2_{key}"] = l2(plans)
            row[f"plans_per_s_{key}"] = len(plans) / seconds
        tokenizer = planner.backend.tokenizer
        target = build_chat(val[0], encoder, reasoning=False).assistant
        row["trajectory_tokens"] = len(tokenizer(target, add_special_tokens=False)["input_ids"])
        untrained = build_embedded_model(EmbeddedModelConfig(), tokenizer, seed=args.seed).eval()
        for constrained in (True, False):
            backend = LocalBackend(untrained, tokenizer, constrained=constrained, max_new_tokens=160)
            plans = LanguageModelPlanner(backend, encoder, reasoning=False).plan(observations[:32])
            row[f"untrained_valid_{'constrained' if constrained else 'free'}"] = valid_rate(plans)
            if constrained:  # what the format leaves to the model, and what it fixes
                row["chosen_per_plan"] = backend.stats.chosen_tokens / len(plans)
                row["forced_per_plan"] = backend.stats.forced_tokens / len(plans)
        rows[split] = row
        (args.out / "results.json").write_text(json.dumps(rows, indent=2))

    print(f"{len(val)} val frames of {args.data}; {args.epochs} epochs (at most {args.minutes} min) per split")
    print("L2: m, ST-P3 average; frames without a valid answer count with the constant-velocity fallback")
    print(
        "split    traj tokens (chosen+forced)  epochs  minutes  L2 constrained  L2 free  "
        "valid constrained/free  untrained valid c/f  plans/s"
    )
    for name in ("paper", "digits"):
        r = rows[name]
        print(
            f"{name:8s} {r['trajectory_tokens']:11d} ({r['chosen_per_plan']:.0f}+{r['forced_per_plan']:.0f})  "
            f"{r['epochs']:6.2f}  {r['train_minutes']:7.1f}  {r['l2_constrained']:14.3f}  {r['l2_free']:7.3f}"
            f"  {r['valid_constrained']:10.0%} / {r['valid_free']:4.0%}  {r['untrained_valid_constrained']:12.0%} / "
            f"{r['untrained_valid_free']:4.0%}  {r['plans_per_s_constrained']:7.1f}"
        )
    print(f"constant-velocity L2 {rows['constant-velocity']['l2']:.3f}")
    ratio = rows["digits"]["l2_constrained"] / rows["paper"]["l2_constrained"]
    print(f"digits / paper L2 (constrained): {ratio:.2f}")


if __name__ == "__main__":
    main()
