"""Model specs: the one reading of every ``--model`` and ``--planner`` value, and the planner each names.

A spec is one of::

    embedded        the packaged checkpoint, ``gptdriver/checkpoints/embedded/`` (a run directory)
    DIR             a directory: a language-model run made by ``gptdriver train``, or a planner
                    saved by ``gptdriver baseline NAME --save``
    hf:PATH         a Hugging Face causal LM (a local directory or hub id), not trained to plan
    openai:MODEL    the OpenAI API, or any OpenAI-compatible server (``base_url``)
    baseline:NAME   an analytic baseline (a learned one must be trained and saved first: pass its DIR)

:func:`parse_model_spec` reads a spec without loading anything, so a command refuses a bad one at
once, in one line naming it; :func:`load_spec_planner` loads the planner it names.
:func:`load_language_planner` loads the local language models (``embedded``, a run, ``hf:``) with
a :class:`~gptdriver.planners.lm.decoding.DecodingConfig`.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from gptdriver.errors import GptDriverError
from gptdriver.planners.base import Planner
from gptdriver.planners.lm import run as runs
from gptdriver.planners.lm.decoding import DEFAULT_PROPOSAL_BLEND, DecodingConfig
from gptdriver.planners.lm.openai_backend import OPENAI_PREFIX

EMBEDDED = runs.EMBEDDED
HF_PREFIX = runs.HF_PREFIX
BASELINE_PREFIX = "baseline:"

# Kinds of spec. A directory is a "run" when its config.json names the language-model planner.
KINDS = ("embedded", "run", "hf", "openai", "baseline", "saved")
LOCAL_LANGUAGE_MODELS = ("embedded", "run", "hf")
LANGUAGE_MODELS = (*LOCAL_LANGUAGE_MODELS, "openai")
RUN_KINDS = ("embedded", "run")  # trained here: a run directory, which may hold an experience memory
TRAINABLE = ("embedded", "hf")  # what training starts from: a new (or the shipped) embedded model, or hf:PATH
_FORMS = {
    "embedded": "embedded",
    "run": "a run directory",
    "hf": "hf:PATH",
    "openai": "openai:MODEL",
    "baseline": "baseline:NAME",
    "saved": "a saved planner directory",
}


@dataclass(frozen=True)
class ModelSpec:
    """A parsed spec. text: as given; kind: one of :data:`KINDS`; target: what follows the prefix
    (the model name, the hf PATH, the baseline NAME) or the directory."""

    text: str
    kind: str
    target: str

    @property
    def is_language_model(self) -> bool:
        return self.kind in LANGUAGE_MODELS

    @property
    def is_openai(self) -> bool:
        return self.kind == "openai"

    @property
    def is_embedded(self) -> bool:
        """``embedded``, or a run directory trained from the embedded model."""
        return self.kind == "embedded" or (self.kind == "run" and runs.read_run_config(self.target).model == EMBEDDED)


def forms(kinds: Collection[str]) -> str:
    """How a user writes these kinds of spec, for error messages."""
    return ", ".join(_FORMS[kind] for kind in kinds)


def parse_model_spec(text: str | Path, accepted: Collection[str] = KINDS) -> ModelSpec:
    """Read a spec, checking its form and that what it names exists, without loading a model.

    accepted: the kinds the caller can use (e.g. :data:`LOCAL_LANGUAGE_MODELS` to serve); any other
    is a one-line :class:`~gptdriver.errors.GptDriverError` naming the spec and the accepted forms."""
    text = str(text)
    spec = _parsed(text, accepted)
    if spec.kind not in accepted:
        raise GptDriverError(f"model spec {text!r} is {_FORMS[spec.kind]}; here it must be {forms(accepted)}")
    return spec


def _parsed(text: str, accepted: Collection[str]) -> ModelSpec:
    for kind, prefix, example in (
        ("openai", OPENAI_PREFIX, "openai:gpt-4o-mini"),
        ("hf", HF_PREFIX, "hf:Qwen/Qwen2.5-0.5B-Instruct"),
        ("baseline", BASELINE_PREFIX, "baseline:constant-velocity"),
    ):
        if text.startswith(prefix):
            target = text[len(prefix) :]
            if not target:
                # "hf:PATH needs a path" is what users of hf: have always read.
                wanted = "a path or hub id" if kind == "hf" else "a name"
                raise GptDriverError(
                    f"model spec {text!r}: {_FORMS[kind]} needs {wanted} after {prefix!r}, e.g. {example}"
                )
            if kind == "baseline":
                _check_baseline(text, target)
            return ModelSpec(text, kind, target)
    if text == EMBEDDED:
        return ModelSpec(text, "embedded", text)
    if not {"run", "saved"} & set(accepted):
        raise GptDriverError(f"model spec {text!r}: here it must be {forms(accepted)}")
    directory = Path(text)
    if not directory.is_dir():
        raise GptDriverError(f"{text}: no such run directory (a model spec here is {forms(accepted)})")
    if not (directory / runs.CONFIG_FILE).is_file():
        raise GptDriverError(
            f"{text}: no {runs.CONFIG_FILE}; not a run directory made by 'gptdriver train'"
            + (" nor a saved planner" if "saved" in accepted else "")
        )
    from gptdriver.planners.registry import read_saved_config

    planner = read_saved_config(directory)["planner"]
    return ModelSpec(text, "run" if planner == runs.PLANNER_NAME else "saved", text)


def _check_baseline(text: str, name: str) -> None:
    from gptdriver.planners.registry import baseline_names, planner_spec

    if name not in baseline_names():
        raise GptDriverError(
            f"model spec {text!r}: unknown baseline {name!r}; choose one of {', '.join(baseline_names())}"
        )
    if planner_spec(name).trainable:
        raise GptDriverError(
            f"model spec {text!r}: baseline {name} must be trained first "
            f"(gptdriver baseline {name} --data DATA --out PLANS --save DIR); then pass DIR"
        )


def load_spec_planner(
    spec: ModelSpec | str | Path,
    decoding: DecodingConfig | None = None,
    *,
    reasoning: bool | None = None,
    base_url: str | None = None,
    concurrency: int | None = None,
    ledger: Path | None = None,
    memory_data: str | Path | None = None,
    accepted: Collection[str] = KINDS,
) -> Planner:
    """The planner a spec names. Local language models decode with ``decoding``; ``openai:``
    models talk to ``base_url`` (None: OpenAI's), ``concurrency`` requests at once, and keep their
    answers in ``ledger``. reasoning: None plans as a run was trained (with reasoning for ``hf:``
    and ``openai:`` models). decoding None: the defaults. memory_data: see :func:`load_language_planner`."""
    if not isinstance(spec, ModelSpec):
        spec = parse_model_spec(spec, accepted)
    if memory_data is not None and spec.kind not in RUN_KINDS:
        raise _no_memory(spec)
    if spec.kind == "openai":
        from gptdriver.planners.lm.openai_backend import backend_from_spec
        from gptdriver.planners.lm.planner import LanguageModelPlanner

        if decoding is not None and decoding.proposal_blend:
            raise _no_proposal(spec, decoding.proposal_blend)
        backend = backend_from_spec(
            spec.text, base_url=base_url, max_concurrency=concurrency, ledger=ledger, progress=False
        )
        decoding = decoding or DecodingConfig()
        return LanguageModelPlanner(
            backend,
            reasoning=True if reasoning is None else reasoning,
            reflection=decoding.reflection,
            reflection_margin_m=decoding.reflection_margin_m,
            reflection_lanes=decoding.reflection_lanes,
        )
    if spec.kind in LOCAL_LANGUAGE_MODELS:
        return load_language_planner(spec, decoding, reasoning=reasoning, memory_data=memory_data)
    from gptdriver.planners.registry import load_planner, make_planner

    if spec.kind == "baseline":
        return make_planner(spec.target)
    return load_planner(spec.target)


def load_language_planner(
    spec: ModelSpec | str | Path,
    decoding: DecodingConfig | None = None,
    *,
    reasoning: bool | None = None,
    device: str | None = None,
    memory_data: str | Path | None = None,
):
    """A :class:`~gptdriver.planners.lm.planner.LanguageModelPlanner` for a local model: a run
    directory, ``hf:PATH`` or ``embedded`` (the packaged checkpoint), decoding with ``decoding``
    (None: the defaults). A run's prompt reads the tools it was trained with (its experience
    memory, its proposal's planner: :mod:`~gptdriver.planners.prompt_tools`), and a run with a
    proposal blends it in at the shares its ``proposal_blend.json`` holds, if it has one
    (``decoding.proposal_blend`` None; :mod:`~gptdriver.planners.lm.blend`).

    reasoning: None plans the way the run was trained (with reasoning for ``hf:`` models).
    device: ``cuda`` when available, else ``cpu``.
    memory_data: a dataset whose train split the run's experience memory is rebuilt from (a run
        trained with ``--memory K``), instead of the memory saved in the run.
    """
    from gptdriver.language.prompts import PromptEncoder
    from gptdriver.planners.lm.blend import ProposalBlend
    from gptdriver.planners.lm.local_backend import LocalBackend
    from gptdriver.planners.lm.planner import LanguageModelPlanner
    from gptdriver.planners.prompt_tools import PromptTools

    decoding = decoding or DecodingConfig()
    if not isinstance(spec, ModelSpec):
        spec = parse_model_spec(spec, LOCAL_LANGUAGE_MODELS)
    if memory_data is not None and spec.kind not in RUN_KINDS:
        raise _no_memory(spec)
    if spec.kind == "hf":
        model, tokenizer = runs.load_hf_model(spec.target, device, decoding.dtype)
        encoder, trained_reasoning, name, run_dir = PromptEncoder(), True, spec.text, None
        tools = PromptTools()
    else:
        run_dir = _embedded_run_dir() if spec.kind == "embedded" else Path(spec.target)
        config = runs.read_run_config(run_dir)
        prompt_config = config.prompt_config(run_dir)
        tools = PromptTools.load(run_dir, prompt_config, _memory_frames(memory_data, prompt_config, run_dir))
        encoder = tools.encoder(prompt_config)
        model, tokenizer = runs.load_run_model(run_dir, config, device, decoding.dtype)
        trained_reasoning, name = config.reasoning, f"local:{run_dir.name}"
    backend = LocalBackend(model, tokenizer, decoding, name=name, converses=spec.kind == "hf")
    blend: ProposalBlend | float = 0.0
    if decoding.proposal_blend is not None:
        if decoding.proposal_blend and tools.proposal is None:
            raise _no_proposal(spec, decoding.proposal_blend)
        blend = decoding.proposal_blend
    elif tools.proposal is not None:
        # The run's own fit (experiment proposal-blend), else the default share.
        saved = ProposalBlend.load(run_dir) if run_dir is not None else None
        blend = saved if saved is not None else DEFAULT_PROPOSAL_BLEND
    return LanguageModelPlanner(
        backend,
        encoder,
        reasoning=trained_reasoning if reasoning is None else reasoning,
        run_dir=run_dir,
        reflection=decoding.reflection,
        reflection_margin_m=decoding.reflection_margin_m,
        reflection_lanes=decoding.reflection_lanes,
        candidate_sources=tools.candidate_sources(),
        proposal_blend=blend,
    )


def _no_proposal(spec: ModelSpec, blend: float) -> GptDriverError:
    return GptDriverError(f"--proposal-blend {blend}: {spec.text} reads no learned proposal (train --proposal)")


def _no_memory(spec: ModelSpec) -> GptDriverError:
    return GptDriverError(f"--memory rebuilds a run's experience memory; {spec.kind}: models have none")


def _memory_frames(memory_data: str | Path | None, prompt_config, run_dir: Path):
    """The train frames of ``memory_data`` to rebuild a run's memory from; None: the saved memory."""
    if memory_data is None:
        return None
    if not prompt_config.memory_k:
        raise GptDriverError(f"{run_dir} was trained without --memory; --memory {memory_data} has no memory to rebuild")
    from gptdriver.dataset import load_dataset

    frames = load_dataset(memory_data).split("train")
    if not frames:
        raise GptDriverError(f"{memory_data}: the train split is empty; the memory has nothing to remember")
    return frames


def _embedded_run_dir() -> Path:
    packaged = runs.packaged_embedded_dir()
    if not runs.is_run_dir(packaged):
        raise GptDriverError(
            "no packaged embedded checkpoint is installed (gptdriver/checkpoints/embedded/); train one first: "
            "'gptdriver train --data DIR --model embedded --out RUN', then plan with '--model RUN'"
        )
    return packaged


def language_planner_loader(spec: ModelSpec | str | Path, decoding: DecodingConfig | None = None, **options):
    """A picklable function that loads :func:`load_language_planner` ``(spec, decoding, **options)``
    quietly: what a planning worker process calls (see :mod:`gptdriver.planners.workers`)."""
    return partial(_load_quietly, spec, decoding or DecodingConfig(), options)


def _load_quietly(spec, decoding, options):
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # one bar per worker would garble the planning bar
    return load_language_planner(spec, decoding, **options)
