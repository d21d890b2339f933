"""Supervised fine-tuning of a local language model on a dataset's chat examples.

Each train frame becomes GPT-Driver's prompt and its target answer (reasoning and the human
trajectory, :func:`gptdriver.language.chat.build_chat`). The loss is the language-modelling loss on
the answer's tokens only: prompt tokens are labelled -100 (``meta_action_weight`` can weigh the
meta action's tokens above the rest, and ``number_loss_weight`` adds a regression loss on the
trajectory's numbers, :mod:`~gptdriver.planners.lm.number_loss`). Training runs on the Hugging Face
``Trainer``, so ``accelerate launch gptdriver train ...`` spreads it over GPUs and nodes unchanged.

The run directory (:mod:`gptdriver.planners.lm.run`) gets checkpoints as training goes; a rerun
with the same ``--out`` resumes from the last complete one (a run killed at any moment loses at
most the steps since it). ``max_minutes`` stops cleanly, saving a checkpoint and a usable model.
Evaluations log the validation loss and the validation L2 of a few planned frames (constrained
decoding, so every frame counts); TensorBoard logs go to ``RUN/logs``.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from gptdriver.dataset import even_spread, load_dataset, sample_scenes
from gptdriver import safejson
from gptdriver.errors import FrameError, GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.language.chat import ChatExample, build_chat
from gptdriver.language.formatting import DECIMAL_CHOICES, DECIMALS
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.language.reasoning import META_ACTION_PREFIX
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.lm import run as runs
from gptdriver.planners.lm.embedded import EmbeddedModelConfig, build_embedded_model, parameter_count
from gptdriver.planners.lm.number_loss import NumberVocabulary, number_targets, number_token_loss
from gptdriver.planners.lm.templates import answer_ids, ensure_chat_template, prompt_ids
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer

IGNORE_INDEX = -100  # labels the loss skips: the prompt's tokens and padding
# Settings a resumed run must share with the run it continues.
_RESUME_KEYS = (
    "model", "reasoning", "lora", "number_split", "system_variant", "fraction", "seed", "init_from", "motion_hint",
    "answer_offsets", "acceleration_hint", "decimals", "meta_action_weight", "number_loss_weight", "map_section",
)
# Prompt settings that, unset, follow the run training starts from, else take these values; they
# are also what a run written before a setting existed trained with.
_PROMPT_DEFAULTS = {
    "motion_hint": False, "answer_offsets": False, "acceleration_hint": False, "decimals": DECIMALS, "map_section": False,
}
# Training settings that runs written before they existed trained with.
_SETTING_DEFAULTS = {**_PROMPT_DEFAULTS, "meta_action_weight": 1.0, "number_loss_weight": 0.0}


FINE_TUNE_LEARNING_RATE = 3e-4  # the embedded model, starting from a trained run


@dataclass(frozen=True)
class TrainingConfig:
    """model: ``embedded`` (a new embedded model) or ``hf:PATH``.
    fraction: the share of train scenes used (sampled by scene, seeded).
    epochs, max_steps: how long (max_steps, when set, wins); max_minutes: a wall-clock limit.
    fit_to_time: fit the cosine schedule to ``max_minutes``: the run measures its speed as it goes
        and ends its schedule (learning rate 0) at the step it can reach by then, instead of
        stopping mid-schedule at a high learning rate. The fitted step count is saved with the run,
        so a resume finishes that schedule; it never grows past ``epochs`` / ``max_steps``.
    reasoning: train on reasoning + trajectory, or the trajectory alone.
    lora: LoRA adapters (``hf:`` models; False: full fine-tuning). lora_rank: their rank.
    learning_rate: None picks 1e-3 (a new embedded model), 3e-4 (an embedded model from
        ``init_from``), 2e-4 (LoRA) or 5e-5 (full).
    number_split, word_vocab_size: the embedded tokenizer; embedded: its model size.
    system_variant: the system message; None: ``short`` for the embedded model (a constant prompt
        teaches a model trained from scratch nothing), ``full`` for ``hf:`` models.
    eval_frames: validation frames planned at each evaluation (the loss uses 4x as many).
    evaluations: evaluations and checkpoints per run.
    init_from: a finished embedded run directory (e.g. the packaged checkpoint) whose weights and
        tokenizer training starts from, instead of a new model.
    motion_hint: put the ego's constant-velocity rollout in the prompt
        (:class:`~gptdriver.language.prompts.PromptConfig`); None: as the ``init_from`` run was
        trained, else off (GPT-Driver's prompt).
    answer_offsets: write the target trajectory as offsets from that rollout; None: as the
        ``init_from`` run was trained, else off (GPT-Driver's absolute waypoints).
    acceleration_hint: put the ego's constant-acceleration rollout in the prompt too; None: as the
        ``init_from`` run was trained, else off.
    decimals: of every number in prompts and answers, 1 or 2; None: as the ``init_from`` run was
        trained, else 2 (GPT-Driver's).
    map_section: put the map section (route lane-following rollout, adjacent lanes) in the prompt;
        None: as the ``init_from`` run was trained, else off.
    bf16: bfloat16 autocast (mixed precision, float32 weights); None: where the hardware makes it
        fast (CUDA with bf16, CPUs with AMX/AVX512-BF16: 1.7x the float32 tokens/s here).
    meta_action_weight: the train loss's weight on the meta action's tokens (``Meta Action: ...``),
        the other answer tokens weighing 1. The validation loss stays unweighted, so runs compare.
    number_loss_weight: the weight of the trajectory numbers' regression loss
        (:mod:`~gptdriver.planners.lm.number_loss`) added to the train loss; 0: cross entropy alone.
        The validation loss stays the cross entropy alone.
    """

    model: str = runs.EMBEDDED
    fraction: float = 1.0
    epochs: float = 3.0
    max_steps: int | None = None
    max_minutes: float | None = None
    fit_to_time: bool = False
    seed: int = 0
    reasoning: bool = True
    lora: bool = True
    lora_rank: int = 16
    batch_size: int = 8
    learning_rate: float | None = None
    number_split: str = "paper"
    word_vocab_size: int = 1536
    embedded: EmbeddedModelConfig = field(default_factory=EmbeddedModelConfig)
    system_variant: str | None = None
    eval_frames: int = 16
    evaluations: int = 10
    init_from: str | None = None
    bf16: bool | None = None
    motion_hint: bool | None = None
    answer_offsets: bool | None = None
    acceleration_hint: bool | None = None
    decimals: int | None = None
    map_section: bool | None = None
    meta_action_weight: float = 1.0
    number_loss_weight: float = 0.0

    def __post_init__(self):
        if self.model != runs.EMBEDDED and not self.model.startswith(runs.HF_PREFIX):
            raise GptDriverError(f"--model must be 'embedded' or 'hf:PATH' to train, got {self.model!r}")
        if not 0 < self.fraction <= 1:
            raise GptDriverError(f"--fraction must be in (0, 1], got {self.fraction}")
        if not self.epochs > 0:
            raise GptDriverError(f"--epochs must be positive, got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise GptDriverError(f"max steps must be at least 1, got {self.max_steps}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise GptDriverError(f"--max-minutes must be positive, got {self.max_minutes}")
        if self.fit_to_time and self.max_minutes is None:
            raise GptDriverError("--fit-to-time fits the schedule to --max-minutes; give --max-minutes too")
        if self.batch_size < 1:
            raise GptDriverError(f"--batch-size must be at least 1, got {self.batch_size}")
        if self.learning_rate is not None and not self.learning_rate > 0:
            raise GptDriverError(f"--lr must be positive, got {self.learning_rate}")
        if self.eval_frames < 0 or self.evaluations < 1:
            raise GptDriverError("eval frames must be >= 0 and evaluations >= 1")
        TokenizerConfig(number_split=self.number_split, word_vocab_size=self.word_vocab_size)
        if self.decimals is not None and self.decimals not in DECIMAL_CHOICES:
            raise GptDriverError(f"--decimals must be 1 or 2, got {self.decimals}")
        if not self.meta_action_weight > 0:
            raise GptDriverError(f"--meta-action-weight must be positive, got {self.meta_action_weight}")
        if self.meta_action_weight != 1.0 and not self.reasoning:
            raise GptDriverError("--meta-action-weight weighs the meta action, which --no-reasoning answers lack")
        if not self.number_loss_weight >= 0:
            raise GptDriverError(f"--number-loss must be 0 or more, got {self.number_loss_weight}")
        if self.init_from is not None and not self.is_embedded:
            raise GptDriverError("init_from continues an embedded run; an hf: model starts from its own weights")

    @property
    def is_embedded(self) -> bool:
        return self.model == runs.EMBEDDED

    def _default_learning_rate(self) -> float:
        if self.is_embedded:
            # Fine-tuning the shipped checkpoint on the default demo's data (700 steps, schedule run
            # out): 1e-3 left it worse than it started (1.35 m avg L2 against 1.31), 3e-4 and 1e-4
            # improved it (1.29 m both; 3e-4 collided less).
            return FINE_TUNE_LEARNING_RATE if self.init_from is not None else 1e-3
        return 2e-4 if self.lora else 5e-5

    def resolved(self) -> "TrainingConfig":
        """The config with its automatic choices filled in."""
        rate = self.learning_rate or self._default_learning_rate()
        variant = self.system_variant or ("short" if self.is_embedded else "full")
        bf16 = self.bf16
        if bf16 is None:
            import torch

            bf16 = torch.cuda.is_bf16_supported() if torch.cuda.is_available() else runs.cpu_has_fast_bf16()
        start_prompt = runs.read_run_config(self.init_from).prompt if self.init_from else {}
        inherited = {
            key: start_prompt.get(key, default) if getattr(self, key) is None else getattr(self, key)
            for key, default in _PROMPT_DEFAULTS.items()
        }
        return replace(
            self, learning_rate=rate, system_variant=variant, lora=self.lora and not self.is_embedded, bf16=bf16,
            **inherited,
        )

    def prompt_config(self) -> PromptConfig:
        """The prompts this run trains on (of a :meth:`resolved` config)."""
        return PromptConfig(
            system_variant=self.system_variant,
            motion_hint=bool(self.motion_hint),
            answer_offsets=bool(self.answer_offsets),
            acceleration_hint=bool(self.acceleration_hint),
            decimals=self.decimals,
            map_section=bool(self.map_section),
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Features:
    """One tokenized example: prompt + answer ids, labels masking the prompt, and (weighted
    examples only) each token's loss weight; with a number loss, each token's candidate class and
    scale (:func:`~gptdriver.planners.lm.number_loss.number_targets`; -1 and 0: not a number)."""

    input_ids: list[int]
    labels: list[int]
    loss_weights: list[float] | None = None
    number_classes: list[int] | None = None
    number_scales: list[float] | None = None


def tokenize_example(
    tokenizer, example: ChatExample, meta_action_weight: float = 1.0, numbers: NumberVocabulary | None = None
) -> Features:
    """numbers: the tokenizer's digit tokens, to score the trajectory's numbers; None: no number loss."""
    prompt = prompt_ids(tokenizer, example.prompt())
    answer = answer_ids(tokenizer, example.assistant)
    features = Features(input_ids=prompt + answer, labels=[IGNORE_INDEX] * len(prompt) + answer)
    if meta_action_weight != 1.0:
        answer_weights = meta_action_token_weights(tokenizer, example.assistant, meta_action_weight)
        features.loss_weights = [0.0] * len(prompt) + answer_weights + [1.0]  # the end-of-sequence token
    if numbers is not None:
        classes, scales = number_targets(tokenizer, example.assistant, numbers)
        features.number_classes = [-1] * len(prompt) + classes + [-1]
        features.number_scales = [0.0] * len(prompt) + scales + [0.0]
    return features


def meta_action_token_weights(tokenizer, answer: str, weight: float) -> list[float]:
    """Per token of ``answer`` (tokenized as :func:`answer_ids` does, without its end token): ``weight``
    for the tokens of its ``Meta Action: ...`` line (the newline left out), 1 for the others."""
    encoded = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    start = answer.find(META_ACTION_PREFIX)
    if start < 0:
        raise GptDriverError(f"a target answer has no {META_ACTION_PREFIX.strip()!r} line to weigh: {answer[:80]!r}")
    end = answer.find("\n", start)
    end = len(answer) if end < 0 else end
    # A token weighs as the meta action when its characters overlap the line's.
    return [weight if a < end and b > start else 1.0 for a, b in encoded["offset_mapping"]]


def weighted_token_loss(logits, labels, weights, num_items_in_batch=None):
    """The causal-LM cross entropy with per-token weights: (B, T, V) logits, (B, T) labels (-100 skipped)
    and weights (None: all 1), each position predicting the next one's label. Summed with the weights
    and divided by the labelled tokens (``num_items_in_batch``, the Trainer's count over accumulated
    batches and devices, when given), so weights of 1 give the Trainer's own loss."""
    import torch.nn.functional as F

    logits = logits[:, :-1].float()
    labels = labels[:, 1:]
    losses = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=IGNORE_INDEX, reduction="none")
    if weights is not None:
        losses = losses * weights[:, 1:].to(logits.dtype).reshape(-1)
    count = num_items_in_batch if num_items_in_batch is not None else (labels != IGNORE_INDEX).sum()
    return losses.sum() / count


class ExampleDataset:
    """A torch-style dataset of :class:`Features` (dicts of lists, as the Trainer expects)."""

    def __init__(self, features: Sequence[Features]):
        self.features = list(features)

    def __len__(self) -> int:
        return len(self.features)

    def __getitem__(self, index: int) -> dict:
        item = self.features[index]
        row = {"input_ids": item.input_ids, "labels": item.labels}
        row.update({name: getattr(item, name) for name in _OPTIONAL_COLUMNS if getattr(item, name) is not None})
        return row


# Per-token columns of Features some examples carry, with their padding and dtype: padding is never scored.
_OPTIONAL_COLUMNS = {"loss_weights": (0.0, "float32"), "number_classes": (-1, "long"), "number_scales": (0.0, "float32")}


def collate(pad_id: int):
    """Right-pad a batch; padding gets attention 0, label -100, loss weight 0 and no number class."""

    def collate_batch(items: list[dict]) -> dict:
        import torch

        width = max(len(item["input_ids"]) for item in items)
        columns = {
            "input_ids": torch.full((len(items), width), pad_id, dtype=torch.long),
            "labels": torch.full((len(items), width), IGNORE_INDEX, dtype=torch.long),
            "attention_mask": torch.zeros((len(items), width), dtype=torch.long),
        }
        for name, (padding, dtype) in _OPTIONAL_COLUMNS.items():
            if items[0].get(name) is not None:
                columns[name] = torch.full((len(items), width), padding, dtype=getattr(torch, dtype))
        for row, item in enumerate(items):
            n = len(item["input_ids"])
            columns["attention_mask"][row, :n] = 1
            for name in columns.keys() - {"attention_mask"}:
                columns[name][row, :n] = torch.tensor(item[name])
        return columns

    return collate_batch


def chat_examples(frames: Sequence[Frame], encoder: PromptEncoder, reasoning: bool) -> tuple[list, list[ChatExample], int]:
    """The frames that have a training target, their examples, and how many were skipped."""
    kept, examples, skipped = [], [], 0
    for frame in frames:
        try:
            examples.append(build_chat(frame, encoder, reasoning=reasoning))
        except FrameError:  # an incomplete human future: no target
            skipped += 1
            continue
        kept.append(frame)
    return kept, examples, skipped


def validation_l2(planner, frames: Sequence[Frame]) -> float:
    """Mean L2 (metres, over frames and the 6 steps) of ``frames`` planned with the current weights
    by a planner over a LocalBackend. Decoding is constrained, so every frame that fits the model
    has a trajectory."""
    from gptdriver.evaluation.metrics import l2_per_step

    planner.backend.weights_changed()
    plans = planner.plan([f.observation for f in frames])
    pairs = [(p.trajectory, f.truth.future) for p, f in zip(plans, frames) if p.trajectory is not None]
    if not pairs:  # every prompt was too long for the model
        return float("nan")
    planned, truth = (np.array(side, dtype=np.float64) for side in zip(*pairs))
    return float(l2_per_step(planned, truth).mean())


# ---------------------------------------------------------------------------------------------
# The run: data, tokenizer, model, Trainer
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainingResult:
    run_dir: Path
    metrics: dict
    resumed_from: str | None


def train_language_model(data: str | Path, out: str | Path, config: TrainingConfig, *, resume: bool = True, console=None) -> TrainingResult:
    """Fine-tune ``config.model`` on the train split of ``data`` into the run directory ``out``.

    With ``resume`` an existing run continues from its last checkpoint (its settings must match);
    without, an existing run is started over.
    """
    from accelerate import PartialState

    config = config.resolved()
    run_dir = Path(out)
    dataset = load_dataset(data)
    train_frames = dataset.split("train")
    if not train_frames:
        raise GptDriverError(f"{data}: the train split has no frames")
    if config.fraction < 1:
        scenes = set(sample_scenes([f.scene_id for f in train_frames], config.fraction, seed=config.seed))
        train_frames = [f for f in train_frames if f.scene_id in scenes]
    encoder = PromptEncoder(config.prompt_config())
    train_frames, train_examples, skipped = chat_examples(train_frames, encoder, config.reasoning)
    if not train_examples:
        raise GptDriverError(f"{data}: no train frame has a complete human future to learn from")
    val_frames, val_examples, _ = chat_examples(dataset.split("val"), encoder, config.reasoning)

    state = PartialState()
    with state.main_process_first():
        if state.is_main_process:
            sweep_stale_partials_in(run_dir)
            _prepare_run_dir(run_dir, config, resume)
        tokenizer = _tokenizer(run_dir, config, train_examples, state.is_main_process)
    if state.is_main_process:
        runs.write_run_config(run_dir, _run_config(config, data, len(train_frames), skipped))

    model = _model(config, tokenizer)
    limit = getattr(model.config, "max_position_embeddings", None)
    numbers = NumberVocabulary.of(tokenizer) if config.number_loss_weight > 0 else None
    train_features = _features(tokenizer, train_examples, limit, config.meta_action_weight, numbers)
    val_loss_features = _features(tokenizer, _spread(val_examples, 4 * config.eval_frames), limit)
    n_parameters = parameter_count(model)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)

    checkpoint = _last_checkpoint(run_dir / runs.CHECKPOINTS_DIR) if resume else None
    trainer, schedule, time_limit = _trainer(
        model, tokenizer, encoder, config, run_dir, train_features, val_loss_features,
        _spread(val_frames, config.eval_frames), _spread(val_examples, config.eval_frames), console,
        fitted=_fitted_schedule(run_dir) if checkpoint else None, numbers=numbers,
    )
    # A finished run has nothing left to train (the Trainer would take one step more).
    if checkpoint is not None and _step(checkpoint) >= _planned_steps(trainer) and (run_dir / runs.METRICS_FILE).exists():
        if state.is_main_process:
            done = runs.read_run_config(run_dir)
            done.status = "done"
            runs.write_run_config(run_dir, done)
        metrics = safejson.read(run_dir / runs.METRICS_FILE, "training metrics file")
        return TrainingResult(run_dir=run_dir, metrics=metrics, resumed_from=str(checkpoint))
    started = time.perf_counter()
    output = trainer.train(resume_from_checkpoint=str(checkpoint) if checkpoint else None)
    seconds = time.perf_counter() - started
    stopped = time_limit is not None and time_limit.stopped

    metrics = {
        "parameters": n_parameters,
        "trainable_parameters": trainable,
        "train_frames": len(train_frames),
        "skipped_frames": skipped,
        "steps": trainer.state.global_step,
        "max_steps": trainer.state.max_steps,
        "schedule_steps": schedule.horizon,  # where the learning rate reaches 0 (fitted with fit_to_time)
        "epochs": trainer.state.epoch,
        "train_loss": output.training_loss,
        "train_seconds": seconds,
        "train_tokens_per_second": _tokens_per_second(trainer, output, seconds),
        "stopped_by_time_limit": stopped,
        **_last_logged(trainer.state.log_history, ("loss", "eval_loss", "eval_l2")),
    }
    if trainer.is_world_process_zero():
        _save_model(trainer, tokenizer, run_dir)
        runs.write_metrics(run_dir, metrics)
        done = runs.read_run_config(run_dir)
        done.status = "stopped" if stopped else "done"
        runs.write_run_config(run_dir, done)
    return TrainingResult(run_dir=run_dir, metrics=metrics, resumed_from=str(checkpoint) if checkpoint else None)


def _step(checkpoint: Path) -> int:
    return int(checkpoint.name.rpartition("-")[2])


def _planned_steps(trainer) -> int:
    """The optimizer steps the Trainer will run to (per process), as it counts them."""
    if trainer.args.max_steps > 0:
        return trainer.args.max_steps
    per_epoch = max(1, len(trainer.get_train_dataloader()) // trainer.args.gradient_accumulation_steps)
    return math.ceil(trainer.args.num_train_epochs * per_epoch)


def _spread(items: Sequence, count: int) -> list:
    """``count`` items evenly spaced through ``items`` (consecutive frames are near duplicates)."""
    return even_spread(items, count) if count > 0 else []


def _tokens_per_second(trainer, output, seconds: float) -> float:
    """Tokens trained per second of this invocation, evaluations left out (after a resume the
    Trainer's count includes the tokens of the earlier invocations)."""
    seen = trainer.state.num_input_tokens_seen - getattr(trainer, "tokens_at_start", 0)
    training_seconds = output.metrics.get("train_runtime", seconds) - type(trainer).eval_seconds
    return seen / max(training_seconds, 1e-9)


def _prepare_run_dir(run_dir: Path, config: TrainingConfig, resume: bool) -> None:
    if run_dir.exists() and not run_dir.is_dir():
        raise GptDriverError(f"{run_dir} is a file, not a run directory")
    if not run_dir.exists() or not any(run_dir.iterdir()):
        return
    if not runs.is_run_dir(run_dir):
        raise GptDriverError(f"{run_dir} exists and is not a gptdriver run; choose another --out")
    previous = runs.read_run_config(run_dir)
    if not resume:
        for name in (runs.MODEL_DIR, runs.CHECKPOINTS_DIR, runs.LOGS_DIR):
            shutil.rmtree(run_dir / name, ignore_errors=True)
        for name in (runs.METRICS_FILE, _FITTED_SCHEDULE_FILE):
            (run_dir / name).unlink(missing_ok=True)
        return
    mine = config.to_dict()
    different = [key for key in _RESUME_KEYS if previous.training.get(key, _SETTING_DEFAULTS.get(key)) != mine[key]]
    if different:
        changes = ", ".join(f"{k}: {previous.training.get(k)!r} -> {mine[k]!r}" for k in different)
        raise GptDriverError(
            f"{run_dir} was trained with other settings ({changes}); use another --out, or --no-resume to start over"
        )


def _run_config(config: TrainingConfig, data, n_frames: int, skipped: int) -> runs.RunConfig:
    prompt = config.prompt_config()
    tokenizer_config = TokenizerConfig(number_split=config.number_split, word_vocab_size=config.word_vocab_size).to_dict()
    embedded = config.embedded.to_dict()
    if config.init_from is not None:  # the starting run's tokenizer and size carry over
        previous = runs.read_run_config(config.init_from)
        tokenizer_config, embedded = previous.tokenizer, previous.embedded
    return runs.RunConfig(
        model=config.model,
        reasoning=config.reasoning,
        prompt=runs.prompt_to_dict(prompt),
        adapter=config.lora,
        tokenizer=tokenizer_config if config.is_embedded else None,
        embedded=embedded if config.is_embedded else None,
        training={**config.to_dict(), "data": str(Path(data).resolve()), "train_frames": n_frames, "skipped_frames": skipped},
    )


def _tokenizer(run_dir: Path, config: TrainingConfig, examples: Sequence[ChatExample], is_main: bool):
    """The embedded tokenizer (trained once, then reloaded on resume) or the base model's."""
    from transformers import AutoTokenizer

    saved = run_dir / runs.MODEL_DIR
    if (saved / "tokenizer.json").exists() or (saved / "tokenizer_config.json").exists():
        return AutoTokenizer.from_pretrained(saved)
    if config.init_from is not None:
        tokenizer = AutoTokenizer.from_pretrained(_init_model_dir(config.init_from))
    elif config.is_embedded:
        texts = (text for example in examples for text in (example.system, example.user, example.assistant))
        tokenizer = train_tokenizer(
            texts, TokenizerConfig(number_split=config.number_split, word_vocab_size=config.word_vocab_size)
        )
    else:
        path = runs.hf_path(config.model)
        try:
            tokenizer = AutoTokenizer.from_pretrained(path)
        except (OSError, ValueError) as exc:
            raise GptDriverError(f"{path}: cannot load its tokenizer ({exc})") from None
        ensure_chat_template(tokenizer, path)
    if is_main:
        tokenizer.save_pretrained(saved)
    return tokenizer


def _features(
    tokenizer, examples: Sequence[ChatExample], max_positions: int | None, meta_action_weight: float = 1.0,
    numbers: NumberVocabulary | None = None,
) -> list[Features]:
    features = [tokenize_example(tokenizer, example, meta_action_weight, numbers) for example in examples]
    if max_positions is not None:
        too_long = [f for f in features if len(f.input_ids) > max_positions]
        if too_long:
            raise GptDriverError(
                f"{len(too_long)} examples are longer than the model's {max_positions} positions "
                f"(longest {max(len(f.input_ids) for f in too_long)} tokens); shorten the prompts (perception range)"
            )
    return features


def _init_model_dir(init_from: str) -> Path:
    """The model directory of a finished, full-weight embedded run to start from."""
    run_dir = Path(init_from)
    previous = runs.read_run_config(run_dir)
    if previous.model != runs.EMBEDDED or previous.adapter or previous.status not in runs.USABLE_STATUSES:
        raise GptDriverError(f"{run_dir}: init_from needs a finished embedded run (it is {previous.model!r}, {previous.status})")
    return run_dir / runs.MODEL_DIR


def _model(config: TrainingConfig, tokenizer):
    from transformers import AutoModelForCausalLM

    if config.init_from is not None:
        return AutoModelForCausalLM.from_pretrained(_init_model_dir(config.init_from))
    if config.is_embedded:
        return build_embedded_model(config.embedded, tokenizer, seed=config.seed)

    path = runs.hf_path(config.model)
    try:
        model = AutoModelForCausalLM.from_pretrained(path)
    except (OSError, ValueError) as exc:
        raise GptDriverError(f"{path}: cannot load a causal language model ({exc})") from None
    if model.config.pad_token_id is None:
        model.config.pad_token_id = tokenizer.pad_token_id
    if not config.lora:
        return model
    from peft import LoraConfig, get_peft_model

    lora = LoraConfig(
        r=config.lora_rank,
        lora_alpha=2 * config.lora_rank,
        lora_dropout=0.05,
        target_modules="all-linear",
        task_type="CAUSAL_LM",
    )
    return get_peft_model(model, lora)


def _last_checkpoint(directory: Path) -> Path | None:
    """The newest complete checkpoint. The Trainer writes ``trainer_state.json`` last, so one killed
    while being written lacks it (or holds it torn)."""
    if not directory.is_dir():
        return None
    candidates = []
    for path in directory.glob("checkpoint-*"):
        if path.name.rpartition("-")[2].isdigit() and _readable_json(path / "trainer_state.json"):
            candidates.append((_step(path), path))
    return max(candidates)[1] if candidates else None


def _readable_json(path: Path) -> bool:
    try:
        safejson.read(path, "checkpoint state")
    except GptDriverError:
        return False
    return True


def _last_logged(history: list[dict], keys: Sequence[str]) -> dict:
    found = {}
    for entry in reversed(history):
        for key in keys:
            if key in entry and key not in found:
                found[key] = entry[key]
    return found


def _save_model(trainer, tokenizer, run_dir: Path) -> None:
    """Write the final model next to the tokenizer, via a temporary directory renamed into place."""
    target = run_dir / runs.MODEL_DIR
    partial = run_dir / f".{runs.MODEL_DIR}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    trainer.save_model(str(partial))
    tokenizer.save_pretrained(partial)
    retired = run_dir / f".{runs.MODEL_DIR}.old"
    shutil.rmtree(retired, ignore_errors=True)
    if target.exists():
        target.rename(retired)
    partial.rename(target)
    shutil.rmtree(retired, ignore_errors=True)


def _trainer(
    model, tokenizer, encoder, config, run_dir, train_features, val_features, l2_frames, l2_examples, console,
    fitted=None, numbers: NumberVocabulary | None = None,
):
    """The Trainer, its learning-rate schedule and its time limit (None without ``max_minutes``).
    fitted: the schedule an earlier invocation of this run fitted to its time (resuming).
    numbers: the tokenizer's digit tokens, where the train loss scores the trajectory's numbers."""
    import torch
    from transformers import Trainer, TrainerCallback, TrainingArguments
    from transformers.integrations import TensorBoardCallback

    steps_per_epoch = math.ceil(len(train_features) / config.batch_size)
    total_steps = config.max_steps or max(1, math.ceil(steps_per_epoch * config.epochs))
    interval = max(1, total_steps // config.evaluations)
    schedule = CosineSchedule(fitted)
    has_val = bool(val_features)
    # The validation planner's free-text budget: the longest target answer, with some room.
    budget = max((len(tokenizer(e.assistant)["input_ids"]) for e in l2_examples), default=32) + 16

    planner = None  # built at the first evaluation, on the unwrapped model

    class SFTTrainer(Trainer):
        eval_seconds = 0.0  # time spent evaluating, left out of the training throughput

        def create_scheduler(self, num_training_steps, optimizer=None):
            from torch.optim.lr_scheduler import LambdaLR

            if self.lr_scheduler is None:  # a function of the schedule's horizon, which fit_to_time moves
                schedule.start(num_training_steps)
                self.lr_scheduler = LambdaLR(optimizer or self.optimizer, lambda step: schedule.factor(step))
            return self.lr_scheduler

        def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
            weights = inputs.pop("loss_weights", None)
            classes, scales = inputs.pop("number_classes", None), inputs.pop("number_scales", None)
            if weights is None and classes is None:  # plain (and the validation loss): the Trainer's own loss
                return super().compute_loss(model, inputs, return_outputs, num_items_in_batch)
            labels = inputs.pop("labels")
            outputs = model(**inputs)
            loss = weighted_token_loss(outputs.logits, labels, weights, num_items_in_batch)
            if classes is not None:
                loss = loss + config.number_loss_weight * number_token_loss(
                    outputs.logits, labels, classes, scales, numbers, num_items_in_batch
                )
            if self.args.average_tokens_across_devices and num_items_in_batch is not None:
                loss = loss * self.accelerator.num_processes  # as the Trainer scales its own loss
            return (loss, outputs) if return_outputs else loss

        def evaluate(self, *args, **kwargs):
            started = time.perf_counter()
            try:
                return self._evaluate_with_l2(*args, **kwargs)
            finally:
                SFTTrainer.eval_seconds += time.perf_counter() - started

        def _evaluate_with_l2(self, *args, **kwargs):
            nonlocal planner
            metrics = super().evaluate(*args, **kwargs)
            if l2_frames and self.is_world_process_zero():
                if planner is None:
                    from gptdriver.planners.lm.decoding import DecodingConfig
                    from gptdriver.planners.lm.local_backend import LocalBackend
                    from gptdriver.planners.lm.planner import LanguageModelPlanner

                    unwrapped = self.accelerator.unwrap_model(self.model)
                    decoding = DecodingConfig(batch_size=len(l2_frames), max_new_tokens=budget)
                    backend = LocalBackend(unwrapped, tokenizer, decoding, decimals=encoder.config.decimals)
                    planner = LanguageModelPlanner(backend, encoder, reasoning=config.reasoning)
                extra = {"eval_l2": validation_l2(planner, l2_frames)}
                self.log(extra)
                metrics.update(extra)
            return metrics

    arguments = TrainingArguments(
        output_dir=str(run_dir / runs.CHECKPOINTS_DIR),
        per_device_train_batch_size=config.batch_size,
        per_device_eval_batch_size=config.batch_size,
        num_train_epochs=config.epochs,
        # A fitted schedule ends where it was fitted to: a resume finishes it, and no more.
        max_steps=fitted["steps"] if fitted else config.max_steps or -1,
        learning_rate=config.learning_rate,
        weight_decay=0.01,
        logging_steps=max(1, min(interval, total_steps // 50 or 1)),
        logging_first_step=True,
        eval_strategy="steps" if has_val else "no",
        eval_steps=interval,
        save_strategy="steps",
        save_steps=interval,
        save_total_limit=2,
        report_to="none",
        disable_tqdm=True,
        seed=config.seed,
        data_seed=config.seed,
        dataloader_num_workers=0,
        remove_unused_columns=False,
        include_num_input_tokens_seen="non_padding",
        train_sampling_strategy="group_by_length",
        use_cpu=not torch.cuda.is_available(),
        bf16=config.bf16,
        ddp_find_unused_parameters=False,  # every weight takes part in each step; the search costs time
    )
    progress = _RichProgress(console, TrainerCallback, schedule)
    time_limit = None
    if config.max_minutes:
        time_limit = _TimeLimit(
            config.max_minutes * 60, TrainerCallback, schedule if config.fit_to_time else None, run_dir, evaluate=has_val
        )
    tensorboard = TensorBoardCallback()
    tensorboard.logging_dir = str(run_dir / runs.LOGS_DIR)
    trainer = SFTTrainer(
        model=model,
        args=arguments,
        data_collator=collate(tokenizer.pad_token_id),
        train_dataset=ExampleDataset(train_features),
        eval_dataset=ExampleDataset(val_features) if has_val else None,
        processing_class=tokenizer,
        callbacks=[tensorboard, progress.callback] + ([time_limit.callback] if time_limit else []),
    )
    from transformers.trainer_callback import PrinterCallback, ProgressCallback

    for default in (PrinterCallback, ProgressCallback):
        trainer.remove_callback(default)

    class TokensAtStart(TrainerCallback):
        def on_train_begin(self, args, state, control, **kwargs):
            trainer.tokens_at_start = state.num_input_tokens_seen  # restored from a checkpoint when resuming

    trainer.add_callback(TokensAtStart())
    return trainer, schedule, time_limit


def cosine_factor(step: int, warmup_steps: int, horizon: int) -> float:
    """The learning-rate factor at ``step``: linear warmup over ``warmup_steps``, then half a cosine
    down to 0 at ``horizon`` (transformers' ``cosine`` schedule), and 0 after it."""
    if step < warmup_steps:
        return step / max(1, warmup_steps)
    progress = min(1.0, (step - warmup_steps) / max(1, horizon - warmup_steps))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


class CosineSchedule:
    """Warmup over the first 1/30 of the steps, then cosine decay to 0 at ``horizon``, which
    fitting to a deadline moves; it never passes ``cap``: the run's steps (``epochs`` /
    ``max_steps``), or what an earlier invocation of a resumed run fitted."""

    def __init__(self, fitted: dict | None = None):
        self.fitted = fitted  # {"steps", "warmup_steps"} saved by an earlier invocation's fit
        self.warmup_steps = self.horizon = self.cap = 0

    def start(self, total_steps: int) -> None:
        """Set out a run of ``total_steps`` optimizer steps (the Trainer's count, per process)."""
        if self.fitted:
            self.warmup_steps, total_steps = self.fitted["warmup_steps"], min(total_steps, self.fitted["steps"])
        else:
            self.warmup_steps = max(1, total_steps // 30)
        self.cap = self.horizon = total_steps

    def to_dict(self) -> dict:
        return {"steps": self.horizon, "warmup_steps": self.warmup_steps}

    def factor(self, step: int) -> float:
        return cosine_factor(step, self.warmup_steps, self.horizon)

    def fit(self, step: int, steps_per_second: float, seconds_left: float) -> int:
        """End the schedule at the step this run reaches in ``seconds_left`` at its measured speed
        (a 2 % margin for the final save), never before ``step`` or past ``cap``."""
        reachable = step + math.floor(steps_per_second * max(0.0, seconds_left) * 0.98)
        self.horizon = max(step, min(self.cap, reachable))
        return self.horizon


_FITTED_SCHEDULE_FILE = "schedule.json"


def _fitted_schedule(run_dir: Path) -> dict | None:
    """The schedule an earlier invocation fitted this run to (``CosineSchedule.to_dict``), if any."""
    path = run_dir / _FITTED_SCHEDULE_FILE
    return safejson.read(path, "fitted schedule") if path.exists() else None


def _clock() -> float:
    return time.monotonic()


class _TimeLimit:
    """Ask the Trainer to save and stop once ``seconds`` of this invocation have passed.

    With a ``schedule`` to fit, each step also refits the schedule's end to the deadline from the
    speed so far (evaluations included), and the run ends, finished, where its schedule does.
    With ``evaluate``, the step it stops at is evaluated too: evaluations are spaced on the steps
    the run planned, so one fitted to a fraction of them might otherwise end without any, or with
    a val loss from long before its last weights."""

    def __init__(
        self, seconds: float, base, schedule: CosineSchedule | None = None, run_dir: Path | None = None,
        evaluate: bool = False,
    ):
        self.seconds = seconds
        self.stopped = False
        outer = self

        def stop(control) -> None:
            control.should_training_stop = True
            control.should_save = True
            control.should_evaluate = control.should_evaluate or evaluate

        class Callback(base):
            def on_train_begin(self, args, state, control, **kwargs):
                outer.started, outer.first_step = _clock(), state.global_step

            def on_step_end(self, args, state, control, **kwargs):
                elapsed = _clock() - outer.started
                if schedule is not None:
                    done = state.global_step - outer.first_step
                    horizon = schedule.fit(state.global_step, done / max(elapsed, 1e-9), outer.seconds - elapsed)
                    schedule.horizon = _same_on_every_process(horizon)
                    if state.global_step >= schedule.horizon:
                        stop(control)
                        return
                if elapsed > outer.seconds and state.global_step < state.max_steps:
                    stop(control)
                    outer.stopped = True

            def on_save(self, args, state, control, **kwargs):
                if schedule is not None and state.is_world_process_zero:
                    (run_dir / _FITTED_SCHEDULE_FILE).write_text(json.dumps(schedule.to_dict()) + "\n")

        self.callback = Callback()


def _same_on_every_process(value: int) -> int:
    """The first process's ``value`` (one number for all processes of a distributed run)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


class _RichProgress:
    """A rich progress bar with the latest train loss, validation loss and validation L2."""

    def __init__(self, console, base, schedule: CosineSchedule):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.progress = Progress(
            TextColumn("training"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[metrics]}"),
            console=console,
            transient=False,
        )
        self.task = None
        self.latest: dict[str, float] = {}
        outer = self

        class Callback(base):
            def on_train_begin(self, args, state, control, **kwargs):
                if state.is_world_process_zero:
                    outer.progress.start()
                    outer.task = outer.progress.add_task(
                        "train", total=schedule.horizon or state.max_steps, completed=state.global_step, metrics=""
                    )

            def on_step_end(self, args, state, control, **kwargs):
                if outer.task is not None:  # the total moves with a schedule fitted to the time
                    outer.progress.update(outer.task, completed=state.global_step, total=schedule.horizon)

            def on_log(self, args, state, control, logs=None, **kwargs):
                if outer.task is None or not logs:
                    return
                for key, label in (("loss", "loss"), ("eval_loss", "val loss"), ("eval_l2", "val L2")):
                    if key in logs:
                        outer.latest[label] = logs[key]
                text = "  ".join(f"{label} {value:.3f}" for label, value in outer.latest.items())
                outer.progress.update(outer.task, metrics=text)

            def on_train_end(self, args, state, control, **kwargs):
                if outer.task is not None:
                    outer.progress.update(outer.task, completed=state.global_step, total=schedule.horizon)
                    outer.progress.stop()

        self.callback = Callback()
