"""What the command modules share: the consoles, options used by
several commands, and :func:`config_from`, which fills a config object from the options of its
fields' names (``tests/test_cli_options.py`` holds the options and the fields together)."""

from __future__ import annotations

from dataclasses import fields

import typer
from rich.console import Console
from rich.markup import escape

from gptdriver.language.prompts import PromptConfig
from gptdriver.planners.lm.decoding import MAX_REFLECTION_MARGIN_M, DecodingConfig

console = Console()
err_console = Console(stderr=True)


def warn(text: str) -> None:
    """A warning line in the CLI's style (on stderr, as errors are)."""
    err_console.print(f"[yellow]warning:[/yellow] {escape(text)}", highlight=False, soft_wrap=True)


def say(text: str) -> None:
    """Plain text out: paths and names may hold brackets that rich would take for markup."""
    console.print(text, highlight=False, markup=False, soft_wrap=True)


def config_from(config_class, options: dict, **overrides):
    """A ``config_class`` dataclass whose fields take the values of the same-named ``options``
    (a command's ``locals()``); ``overrides`` set fields whose options need converting first."""
    names = {field.name for field in fields(config_class)}
    values = {name: value for name, value in options.items() if name in names}
    return config_class(**{**values, **overrides})


# --- evaluation: how plans are scored -------------------------------------------------------------

CONVENTION_HELP = (
    "uniad: the value at step 2k, vehicles only (GPT-Driver's main table); stp3: the mean over steps "
    "1..2k, vehicles and pedestrians (ST-P3/VAD); any: as stp3, but a frame collides if any step up to 2k "
    "does (BEV-Planner)."
)
COLLISION_HELP = "grid: the 0.5 m BEV occupancy grid, cell-exact to VAD (what papers publish); exact: box-box overlap."
SNAP_HELP = (
    "Zero planned coordinates below this many metres before scoring, as AD-MLP does (0.01) against "
    "near-stopped egos flickering on the grid; 0 (default) is VAD's reference."
)
SAMPLE_HELP = (
    "Score only an even spread of N frames of the split (every scene kind represented; the same N frames "
    "as plan --sample N)."
)

# --- one frame of a dataset -----------------------------------------------------------------------

INDEX = typer.Option(None, "--index", help="Position of the frame in the split (0-based).")
TOKEN = typer.Option(None, "--token", help="Token of the frame (instead of --index).")
SPLIT_ALL = typer.Option(None, "--split", help="Look in this split only (default: all frames).")

# --- prompts: the options of PromptConfig (each named as its field) ------------------------------

SYSTEM_PROMPT = typer.Option(
    PromptConfig.system_prompt_path, "--system-prompt", help="A text file that replaces the system message."
)
SYSTEM_VARIANT = typer.Option(
    PromptConfig.system_variant,
    "--system-variant",
    help="full: role, coordinates, inputs, task and output; short: role and output.",
)
PERCEPTION_RANGE = typer.Option(
    PromptConfig.perception_range_m,
    "--perception-range",
    help="Leave out objects with any coordinate beyond this many metres (now or predicted).",
)
FULL_PREDICTION = typer.Option(
    PromptConfig.full_prediction,
    "--full-prediction",
    help="List all 6 predicted positions of each object, not only where it ends up.",
)
MOTION_HINT = typer.Option(
    PromptConfig.motion_hint,
    "--motion-hint",
    help="Add the ego's constant-velocity rollout to the prompt (not in the paper).",
)
MAP = typer.Option(
    PromptConfig.map_section,
    "--map",
    help="Add the map section: the route's lane-following rollout and the adjacent lanes' offsets (not in the paper).",
)
MEMORY = typer.Option(
    PromptConfig.memory_k,
    "--memory",
    min=0,
    help="Add the K past scenes of the dataset's train split most similar by ego status (never the frame's own "
    "scene) and what the human drove in each (Agent-Driver's memory; not in the paper).",
)
PROPOSAL = typer.Option(
    PromptConfig.proposal,
    "--proposal",
    help="Add the trajectory this learned baseline (ego-mlp, context-mlp...) proposes, fitted on the dataset's "
    "train split; train frames get it out of fold, from 5 folds by scene (Agent-Driver's tools; not in the paper).",
)
NO_REASONING = typer.Option(
    False, "--no-reasoning", help="Targets hold the trajectory only, without thoughts and meta action."
)


# --- decoding: the options of DecodingConfig ------------------------------------------------------

SAMPLES = typer.Option(
    DecodingConfig.samples,
    "--samples",
    min=1,
    help="Local language models: plan with the coordinate-wise median of "
    "this many sampled trajectories (the reasoning stays greedy; 1: greedy decoding).",
)
TEMPERATURE = typer.Option(
    DecodingConfig.temperature,
    "--temperature",
    help="Sampling temperature for --samples (0.6 scored best of those measured).",
)
REFLECTION = typer.Option(
    DecodingConfig.reflection,
    "--reflection/--no-reflection",
    help="Language models: check each answer against the objects' predicted futures (the evaluation's box "
    "geometry); where it collides, chat models (openai:, hf:) are asked again naming the object and the time, and "
    "the plan takes the collision-free candidate nearest the answer (other meta actions, samples, constant "
    "velocity, the path braked). Each such frame's record says what happened.",
)
REFLECTION_MARGIN = typer.Option(
    DecodingConfig.reflection_margin_m,
    "--reflection-margin",
    min=0.0,
    max=MAX_REFLECTION_MARGIN_M,
    help="Metres the ego's box grows on every side in self-reflection's check: a safety buffer for driving "
    "(closed loop: fewer collisions at roundabouts). 0 checks the evaluation's box alone, and plans closer to the "
    "logs (lower open-loop L2; docs/models.md).",
)
REFLECTION_LANES = typer.Option(
    DecodingConfig.reflection_lanes,
    "--reflection-lanes/--no-reflection-lanes",
    help="Self-reflection also checks each object driving on along its lane of the map, into every branch "
    "(frames with a map). Off by default: at junctions the branches leave no plan clear, and it measured more "
    "collisions at intersections (docs/results.md).",
)
