"""What the planning benchmarks share: their command-line options, and the frames and planner they
measure (an even spread of a dataset's val split, the model in float32 unless --dtype says otherwise)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np


def add_planning_options(parser: argparse.ArgumentParser, frames: int) -> None:
    parser.add_argument(
        "--data", type=Path, required=True, help="a dataset directory; an even spread of its val split is planned"
    )
    parser.add_argument("--run", default="embedded", help="a run directory, or 'embedded' (the shipped checkpoint)")
    parser.add_argument("--frames", type=int, default=frames)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--dtype", default="float32", help="float32 (the default here) or bfloat16 (plan --dtype)")


def add_whole_plan_options(parser: argparse.ArgumentParser, frames: int) -> None:
    """The options of benchmarks that run whole ``plan`` commands, in ``plan``'s own dtype."""
    parser.add_argument("--data", type=Path, required=True, help="a dataset directory; its val split is planned")
    parser.add_argument("--run", default="embedded", help="a run directory, or 'embedded' (the shipped checkpoint)")
    parser.add_argument("--frames", type=int, default=frames)
    parser.add_argument("--dtype", default="auto", help="auto (plan's default), float32 or bfloat16")


@dataclass
class PlanningSetup:
    """frames: the planned val frames; truth: (N, 6, 2) their human futures, ego frame, metres."""

    frames: list
    observations: list
    truth: np.ndarray
    planner: object


def planning_setup(args: argparse.Namespace) -> PlanningSetup:
    import torch
    from transformers.utils import logging as hf_logging

    from gptdriver.dataset import even_spread, load_dataset
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.spec import load_language_planner

    hf_logging.disable_progress_bar()
    if args.threads:
        torch.set_num_threads(args.threads)
    frames = even_spread(load_dataset(args.data).split("val"), args.frames)
    return PlanningSetup(
        frames=frames,
        observations=[f.observation for f in frames],
        truth=np.stack([f.truth.future for f in frames]),
        planner=load_language_planner(args.run, DecodingConfig(dtype=args.dtype)),
    )


def redecode(planner, **changes) -> None:
    """Plan on with these :class:`~gptdriver.planners.lm.decoding.DecodingConfig` fields changed:
    the backend reads its settings from its config, so setting attributes on it changes nothing."""
    backend = planner.backend
    backend.decoding = replace(backend.decoding, **changes)
    backend.sampling = backend.decoding.sampling()
