"""A run directory: everything needed to plan with a trained language model.

Layout::

    RUN/
      config.json    the planner ("language-model"), the model spec, prompt and reasoning settings,
                     tokenizer and model configs, training settings, status
      model/         a Hugging Face model directory (weights and tokenizer; for LoRA the adapter,
                     over the base model that ``config.json`` names)
      checkpoints/   training checkpoints (``checkpoint-STEP``), for resuming
      logs/          TensorBoard logs
      metrics.json   training metrics: losses, validation L2, tokens per second, parameters

A run's ``model`` is ``embedded`` or ``hf:PATH`` (the base it was trained from). Model specs in
general (``--model``, ``--planner``) are read by :mod:`gptdriver.planners.spec`, which loads runs
with the functions here.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from gptdriver import __version__
from gptdriver.errors import GptDriverError
from gptdriver.io import write_json_atomically
from gptdriver.language.formatting import DECIMALS
from gptdriver.language.prompts import PromptConfig
from gptdriver.planners.lm.decoding import DTYPES
from gptdriver.planners.registry import CONFIG_FILE, read_saved_config

PLANNER_NAME = "language-model"
RUN_FORMAT = 1
MODEL_DIR = "model"
CHECKPOINTS_DIR = "checkpoints"
LOGS_DIR = "logs"
METRICS_FILE = "metrics.json"
SYSTEM_PROMPT_FILE = "system_prompt.txt"
EMBEDDED = "embedded"
HF_PREFIX = "hf:"

# Settings that configs of earlier gptdrivers record, retired once they measured no gain
# (docs/results.md), with the value every run now trains and plans with.
RETIRED_SETTINGS = {
    "answer_offsets": False,
    "acceleration_hint": False,
    "decimals": DECIMALS,
    "meta_action_weight": 1.0,
}

# Run statuses: training (in progress, or killed: resumable), stopped (the time limit: a usable
# model, resumable), done.
USABLE_STATUSES = ("stopped", "done")


def packaged_embedded_dir() -> Path:
    """Where the packaged embedded checkpoint (a run directory) lives once installed."""
    return Path(__file__).resolve().parents[2] / "checkpoints" / EMBEDDED


def embedded_start(from_scratch: bool = False, init_from: str | Path | None = None) -> str | None:
    """The run an embedded training starts from, as ``TrainingConfig.init_from`` takes it:
    ``init_from`` (a run directory, or ``embedded`` for the shipped checkpoint) when given, else the
    shipped checkpoint, as the paper fine-tunes a pretrained model; None (random weights) with
    ``from_scratch`` or when none is installed."""
    if from_scratch:
        if init_from is not None:
            raise GptDriverError("choose --init-from or --from-scratch, not both")
        return None
    if init_from is not None:
        return str(packaged_embedded_dir() if str(init_from) == EMBEDDED else Path(init_from))
    packaged = packaged_embedded_dir()
    return str(packaged) if is_run_dir(packaged) else None


@dataclass
class RunConfig:
    """What ``config.json`` holds. model: ``embedded`` or ``hf:PATH``; adapter: ``model/`` holds a
    LoRA adapter over that base."""

    model: str
    reasoning: bool
    prompt: dict
    adapter: bool = False
    tokenizer: dict | None = None
    embedded: dict | None = None
    training: dict = field(default_factory=dict)
    status: str = "training"

    def to_json(self) -> dict:
        return {"planner": PLANNER_NAME, "format": RUN_FORMAT, "gptdriver_version": __version__, **asdict(self)}

    def prompt_config(self, run_dir: Path) -> PromptConfig:
        values = dict(self.prompt)
        if values.get("system_prompt_path"):
            values["system_prompt_path"] = run_dir / values["system_prompt_path"]
        return PromptConfig(**values)


def prompt_to_dict(config: PromptConfig) -> dict:
    values = asdict(config)
    if config.system_prompt_path is not None:
        values["system_prompt_path"] = SYSTEM_PROMPT_FILE  # copied into the run, relative to it
    return values


def write_run_config(run_dir: Path, config: RunConfig) -> None:
    """Write ``config.json`` atomically (a temporary file renamed over it)."""
    write_json_atomically(run_dir / CONFIG_FILE, config.to_json())


def write_metrics(run_dir: Path, metrics: dict) -> None:
    write_json_atomically(run_dir / METRICS_FILE, metrics)


def is_run_dir(path: Path) -> bool:
    return (path / CONFIG_FILE).is_file()


def read_run_config(run_dir: str | Path) -> RunConfig:
    """The ``config.json`` of a run directory, read as every saved planner's is (:func:`read_saved_config`)."""
    run_dir = Path(run_dir)
    path = run_dir / CONFIG_FILE
    data = read_saved_config(run_dir, what="run directory", made_by="a run directory made by 'gptdriver train'")
    if data["planner"] != PLANNER_NAME:
        raise GptDriverError(f"{path}: not a language-model run (planner is {data['planner']!r})")
    if data.get("format") != RUN_FORMAT:
        raise GptDriverError(f"{path}: run format {data.get('format')!r}, this gptdriver reads {RUN_FORMAT}")
    try:
        return RunConfig(
            model=data["model"],
            reasoning=bool(data["reasoning"]),
            prompt=without_retired(dict(data["prompt"]), path),
            adapter=bool(data.get("adapter", False)),
            tokenizer=data.get("tokenizer"),
            embedded=data.get("embedded"),
            training=without_retired(dict(data.get("training") or {}), path),
            status=str(data.get("status", "training")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise GptDriverError(f"{path}: incomplete run config ({exc})") from None


def without_retired(settings: dict, where) -> dict:
    """``settings`` without the :data:`RETIRED_SETTINGS` (unset, None, means the fixed value); one
    recorded at another value is an error: this gptdriver cannot plan or resume such a run."""
    kept = dict(settings)
    for key, fixed in RETIRED_SETTINGS.items():
        value = kept.pop(key, None)
        if value is not None and value != fixed:
            raise GptDriverError(
                f"{where}: {key} is {value!r}, a setting gptdriver retired (its numbers: docs/results.md); "
                f"only {fixed!r} is supported now: retrain without it"
            )
    return kept


def hf_path(spec: str) -> str:
    """The PATH of ``hf:PATH``, checked to be non-empty."""
    path = spec[len(HF_PREFIX) :]
    if not path:
        raise GptDriverError("--model hf:PATH needs a path or hub id after 'hf:'")
    return path


def configure_torch(threads: int | None = None) -> None:
    """Before a command trains or plans: torch's CPU threads (None: torch's choice), and no
    transformers progress bars (gptdriver shows its own)."""
    from transformers.utils import logging as hf_logging

    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    hf_logging.disable_progress_bar()


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def cpu_has_fast_bf16() -> bool:
    """True on CPUs with bfloat16 matrix units (AMX or AVX512-BF16), where bf16 planning is faster
    than float32 (docs/speed.md)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def inference_dtype(name: str, device: str):
    """The torch dtype for planning: ``auto`` is bfloat16 where it is fast, else float32."""
    import torch

    if name not in DTYPES:
        raise GptDriverError(f"unknown dtype {name!r}; choose {', '.join(DTYPES)}")
    if name == "auto":
        fast = torch.cuda.is_bf16_supported() if device.startswith("cuda") else cpu_has_fast_bf16()
        name = "bfloat16" if fast else "float32"
    return getattr(torch, name)


def _placed(model, device: str | None, dtype: str):
    # oneDNN keeps a compiled primitive for every matrix shape it has met, 1,024 by default, and
    # decoding meets new ones at every batch (its prompt lengths and rows). In bfloat16 they held
    # 155-173 MiB of a 640-frame plan's peak; capped at 8 it planned no slower (docs/speed.md).
    # oneDNN reads it when it makes its first primitive, so it is set before the model first runs;
    # a user's own setting stands.
    os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "8")
    device = device or default_device()
    return model.to(device=device, dtype=inference_dtype(dtype, device)).eval()


def load_hf_model(path: str, device: str | None = None, dtype: str = "auto"):
    """A causal LM and its tokenizer (with a chat template, see ``ensure_chat_template``)."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from gptdriver.planners.lm.templates import ensure_chat_template

    try:
        tokenizer = AutoTokenizer.from_pretrained(path)
        model = AutoModelForCausalLM.from_pretrained(path)
    except (OSError, ValueError) as exc:
        raise GptDriverError(f"{path}: cannot load a causal language model ({exc})") from None
    ensure_chat_template(tokenizer, path)
    return _placed(model, device, dtype), tokenizer


def load_run_model(run_dir: Path, config: RunConfig, device: str | None = None, dtype: str = "auto"):
    """The run's model (LoRA merged into its base, for speed) and tokenizer."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    model_dir = run_dir / MODEL_DIR
    if config.status not in USABLE_STATUSES or not model_dir.is_dir():
        raise GptDriverError(
            f"{run_dir}: its training has not finished (status {config.status!r}); rerun 'gptdriver train' "
            "with the same --out to resume it"
        )
    try:
        tokenizer = AutoTokenizer.from_pretrained(model_dir)
        if config.adapter:
            from peft import PeftModel

            base = AutoModelForCausalLM.from_pretrained(hf_path(config.model))
            model = PeftModel.from_pretrained(base, model_dir).merge_and_unload()
        else:
            model = AutoModelForCausalLM.from_pretrained(model_dir)
    except (OSError, ValueError) as exc:
        raise GptDriverError(f"{model_dir}: cannot load the run's model ({exc})") from None
    return _placed(model, device, dtype), tokenizer
