"""Supervised fine-tuning of a local language model on a dataset's chat examples.

It reads top to bottom: the settings (:class:`TrainingConfig`), the data, the tokenizer and the
model, then the run (:func:`train_language_model`) and the helpers of its directory.

Each train frame becomes GPT-Driver's prompt and its target answer (reasoning and the human
trajectory, :func:`gptdriver.language.chat.build_chat`). The loss is the language-modelling loss on
the answer's tokens only: prompt tokens are labelled -100 (``number_loss_weight`` adds a regression
loss on the trajectory's numbers, :mod:`~gptdriver.planners.lm.number_loss`). Training runs on the
Hugging Face ``Trainer`` (:mod:`~gptdriver.planners.lm.trainer`: the loss, the schedule and the
callbacks), so ``accelerate launch gptdriver train ...`` spreads it over GPUs and nodes unchanged.

The run directory (:mod:`gptdriver.planners.lm.run`) gets checkpoints as training goes; a rerun
with the same ``--out`` resumes from the last complete one (a run killed at any moment loses at
most the steps since it). ``max_minutes`` stops cleanly, saving a checkpoint and a usable model.
Evaluations log the validation loss and the validation L2 of a few planned frames (constrained
decoding, so every frame counts); TensorBoard logs go to ``RUN/logs``.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from gptdriver import safejson
from gptdriver.dataset import even_spread, load_dataset, sample_scenes
from gptdriver.errors import FrameError, GptDriverError
from gptdriver.frames.types import Frame
from gptdriver.language.chat import ChatExample, build_chat
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.lm import run as runs
from gptdriver.planners.lm.embedded import EmbeddedModelConfig, build_embedded_model, parameter_count
from gptdriver.planners.lm.number_loss import NumberVocabulary, number_targets
from gptdriver.planners.lm.templates import answer_ids, ensure_chat_template, prompt_ids
from gptdriver.planners.lm.tokenizer import TokenizerConfig, train_tokenizer
from gptdriver.planners.prompt_tools import PromptTools

IGNORE_INDEX = -100  # labels the loss skips: the prompt's tokens and padding
# Settings a resumed run must share with the run it continues.
_RESUME_KEYS = (
    "model",
    "reasoning",
    "lora",
    "number_split",
    "system_variant",
    "fraction",
    "seed",
    "init_from",
    "motion_hint",
    "number_loss_weight",
    "map_section",
    "memory_k",
    "proposal",
)
# Prompt settings that, unset, follow the run training starts from, else take these values; they
# are also what a run written before a setting existed trained with.
_PROMPT_DEFAULTS = {"motion_hint": False, "map_section": False, "memory_k": 0, "proposal": None}
# Training settings that runs written before they existed trained with.
_SETTING_DEFAULTS = {**_PROMPT_DEFAULTS, "number_loss_weight": 0.0}
NO_PROPOSAL = "none"  # --proposal none: no proposal, even where the starting run had one


FINE_TUNE_LEARNING_RATE = 3e-4  # the embedded model, starting from a trained run
_FITTED_SCHEDULE_FILE = "schedule.json"  # the schedule a run fitted to its time, for a resume to keep


# ---------------------------------------------------------------------------------------------
# The settings
# ---------------------------------------------------------------------------------------------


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
    map_section: put the map section (route lane-following rollout, adjacent lanes) in the prompt;
        None: as the ``init_from`` run was trained, else off.
    memory_k: put this many past scenes of an experience memory of the train frames in the prompt
        (never the frame's own scene); 0: none; None: as the ``init_from`` run was trained, else
        none. The memory is rebuilt from this run's train frames and saved in the run.
    proposal: put this learned baseline's trajectory in the prompt (e.g. ``ego-mlp``): out of fold
        on the train frames (5 folds by scene), from the baseline fitted on them all elsewhere; the
        fitted baseline is saved in the run. ``"none"``: none; None: as the ``init_from`` run was
        trained (refitted on this run's train frames), else none.
    bf16: bfloat16 autocast (mixed precision, float32 weights); None: where the hardware makes it
        fast (CUDA with bf16, CPUs with AMX or AVX512-BF16).
    number_loss_weight: the weight of the trajectory numbers' regression loss
        (:mod:`~gptdriver.planners.lm.number_loss`) added to the train loss; 0: cross entropy alone.
        The validation loss stays the cross entropy alone. Kept for runs at a larger scale (a GPU
        run gets the thousands of steps it was never measured at; at a short CPU budget it gained
        nothing: docs/results.md, "Levers kept for a larger scale").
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
    map_section: bool | None = None
    memory_k: int | None = None
    proposal: str | None = None
    number_loss_weight: float = 0.0

    def __post_init__(self):
        if self.model != runs.EMBEDDED and not self.model.startswith(runs.HF_PREFIX):
            raise _invalid("model", "--model", f"must be 'embedded' or 'hf:PATH' to train, got {self.model!r}")
        if not 0 < self.fraction <= 1:
            raise _invalid("fraction", "--fraction", f"must be in (0, 1], got {self.fraction}")
        if not self.epochs > 0:
            raise _invalid("epochs", "--epochs", f"must be positive, got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise _invalid("max_steps", "--max-steps", f"must be at least 1, got {self.max_steps}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise _invalid("max_minutes", "--max-minutes", f"must be positive, got {self.max_minutes}")
        if self.fit_to_time and self.max_minutes is None:
            raise _invalid("fit_to_time", "--fit-to-time", "fits the schedule to --max-minutes; give --max-minutes too")
        if self.batch_size < 1:
            raise _invalid("batch_size", "--batch-size", f"must be at least 1, got {self.batch_size}")
        if self.learning_rate is not None and not self.learning_rate > 0:
            raise _invalid("learning_rate", "--lr", f"must be positive, got {self.learning_rate}")
        if self.eval_frames < 0 or self.evaluations < 1:
            raise _invalid(
                "eval_frames", "", f"must be >= 0 and evaluations >= 1, got {self.eval_frames}, {self.evaluations}"
            )
        TokenizerConfig(number_split=self.number_split, word_vocab_size=self.word_vocab_size)
        if self.memory_k is not None and (not isinstance(self.memory_k, int) or self.memory_k < 0):
            raise _invalid("memory_k", "--memory", f"must be 0 or more past scenes, got {self.memory_k!r}")
        if not self.number_loss_weight >= 0:
            raise _invalid("number_loss_weight", "--number-loss", f"must be 0 or more, got {self.number_loss_weight}")
        if self.init_from is not None and not self.is_embedded:
            raise _invalid(
                "init_from", "--init-from", "continues an embedded run; an hf: model starts from its own weights"
            )

    @property
    def is_embedded(self) -> bool:
        return self.model == runs.EMBEDDED

    def _default_learning_rate(self) -> float:
        if self.is_embedded:
            # Fine-tuning the shipped checkpoint, 1e-3 left it worse than it started and 3e-4
            # improved it (docs/models.md, "Training").
            return FINE_TUNE_LEARNING_RATE if self.init_from is not None else 1e-3
        return 2e-4 if self.lora else 5e-5

    def resolved(self) -> TrainingConfig:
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
        if inherited["proposal"] == NO_PROPOSAL:
            inherited["proposal"] = None
        return replace(
            self,
            learning_rate=rate,
            system_variant=variant,
            lora=self.lora and not self.is_embedded,
            bf16=bf16,
            **inherited,
        )

    def prompt_config(self) -> PromptConfig:
        """The prompts this run trains on (of a :meth:`resolved` config)."""
        return PromptConfig(
            system_variant=self.system_variant,
            motion_hint=bool(self.motion_hint),
            map_section=bool(self.map_section),
            memory_k=self.memory_k,
            proposal=self.proposal,
        )

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# The data: chat examples, tokenized with the prompt masked out of the loss
# ---------------------------------------------------------------------------------------------


def chat_examples(
    frames: Sequence[Frame], encoder: PromptEncoder, reasoning: bool
) -> tuple[list, list[ChatExample], int]:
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


@dataclass
class Features:
    """One tokenized example: prompt + answer ids and labels masking the prompt; with a number loss,
    each token's candidate class and scale (:func:`~gptdriver.planners.lm.number_loss.number_targets`;
    -1 and 0: not a number)."""

    input_ids: list[int]
    labels: list[int]
    number_classes: list[int] | None = None
    number_scales: list[float] | None = None


def tokenize_example(tokenizer, example: ChatExample, numbers: NumberVocabulary | None = None) -> Features:
    """numbers: the tokenizer's digit tokens, to score the trajectory's numbers; None: no number loss."""
    prompt = prompt_ids(tokenizer, example.prompt())
    answer = answer_ids(tokenizer, example.assistant)
    features = Features(input_ids=prompt + answer, labels=[IGNORE_INDEX] * len(prompt) + answer)
    if numbers is not None:
        classes, scales = number_targets(tokenizer, example.assistant, numbers)
        features.number_classes = [-1] * len(prompt) + classes + [-1]  # the end-of-sequence token
        features.number_scales = [0.0] * len(prompt) + scales + [0.0]
    return features


def _features(
    tokenizer, examples: Sequence[ChatExample], max_positions: int | None, numbers: NumberVocabulary | None = None
) -> list[Features]:
    """Every example tokenized (:func:`tokenize_example`); one longer than the model's positions is an error."""
    features = [tokenize_example(tokenizer, example, numbers) for example in examples]
    if max_positions is not None:
        too_long = [f for f in features if len(f.input_ids) > max_positions]
        if too_long:
            raise GptDriverError(
                f"{len(too_long)} examples are longer than the model's {max_positions} positions "
                f"(longest {max(len(f.input_ids) for f in too_long)} tokens); shorten the prompts (perception range)"
            )
    return features


# Per-token columns of Features some examples carry, with their padding and dtype: padding is never scored.
_OPTIONAL_COLUMNS = {"number_classes": (-1, "long"), "number_scales": (0.0, "float32")}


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


def collate(pad_id: int):
    """Right-pad a batch; padding gets attention 0, label -100 and no number class."""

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


# ---------------------------------------------------------------------------------------------
# The tokenizer and the model
# ---------------------------------------------------------------------------------------------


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


def _model(config: TrainingConfig, tokenizer):
    """The model to train: the ``init_from`` run's, a new embedded model, or the ``hf:`` model (with
    LoRA adapters unless ``lora`` is off)."""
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


def _init_model_dir(init_from: str) -> Path:
    """The model directory of a finished, full-weight embedded run to start from."""
    run_dir = Path(init_from)
    previous = runs.read_run_config(run_dir)
    if previous.model != runs.EMBEDDED or previous.adapter or previous.status not in runs.USABLE_STATUSES:
        raise GptDriverError(
            f"{run_dir}: init_from needs a finished embedded run (it is {previous.model!r}, {previous.status})"
        )
    return run_dir / runs.MODEL_DIR


# ---------------------------------------------------------------------------------------------
# The run: prepare its directory, build the Trainer, train, save
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainingResult:
    run_dir: Path
    metrics: dict
    resumed_from: str | None


def _invalid(name: str, option: str, problem: str) -> GptDriverError:
    """A one-line error naming the TrainingConfig field and the train option that sets it."""
    return GptDriverError(f"training {name}{f' ({option})' if option else ''} {problem}")


def train_language_model(
    data: str | Path, out: str | Path, config: TrainingConfig, *, resume: bool = True, console=None
) -> TrainingResult:
    """Fine-tune ``config.model`` on the train split of ``data`` into the run directory ``out``.

    With ``resume`` an existing run continues from its last checkpoint (its settings must match);
    without, an existing run is started over.
    """
    from accelerate import PartialState

    from gptdriver.planners.lm.trainer import CosineSchedule, ValidationL2, build_trainer

    config = config.resolved()
    run_dir = Path(out)

    # The examples: the train frames (a seeded share of the scenes) and the val frames, as chats.
    dataset = load_dataset(data)
    train_frames = dataset.split("train")
    if not train_frames:
        raise GptDriverError(f"{data}: the train split has no frames")
    if config.fraction < 1:
        scenes = set(sample_scenes([f.scene_id for f in train_frames], config.fraction, seed=config.seed))
        train_frames = [f for f in train_frames if f.scene_id in scenes]
    # The prompt's tools (memory, proposal) learn from the train frames alone, and are saved in the run.
    prompt_config = config.prompt_config()
    tools = PromptTools.build(prompt_config, train_frames, seed=config.seed)
    encoder = tools.encoder(prompt_config)
    train_frames, train_examples, skipped = chat_examples(train_frames, encoder, config.reasoning)
    if not train_examples:
        raise GptDriverError(f"{data}: no train frame has a complete human future to learn from")
    val_frames, val_examples, _ = chat_examples(dataset.split("val"), encoder, config.reasoning)

    # The run directory and the tokenizer (the main process first: it may train the tokenizer).
    state = PartialState()
    with state.main_process_first():
        if state.is_main_process:
            sweep_stale_partials_in(run_dir)
            _prepare_run_dir(run_dir, config, resume)
        tokenizer = _tokenizer(run_dir, config, train_examples, state.is_main_process)
    if state.is_main_process:
        runs.write_run_config(run_dir, _run_config(config, data, len(train_frames), skipped))
        tools.save(run_dir)

    # The model and the tokenized examples: the loss uses 4x as many val frames as the planned L2.
    model = _model(config, tokenizer)
    limit = getattr(model.config, "max_position_embeddings", None)
    numbers = NumberVocabulary.of(tokenizer) if config.number_loss_weight > 0 else None
    train_features = _features(tokenizer, train_examples, limit, numbers)
    val_loss_features = _features(tokenizer, _spread(val_examples, 4 * config.eval_frames), limit)
    l2_frames, l2_examples = _spread(val_frames, config.eval_frames), _spread(val_examples, config.eval_frames)
    validation_l2 = None
    if l2_frames:
        # The validation planner's free-text budget: the longest target answer, with some room.
        budget = max(len(tokenizer(e.assistant)["input_ids"]) for e in l2_examples) + 16
        validation_l2 = ValidationL2(l2_frames, tokenizer, encoder, config.reasoning, budget)

    # The Trainer, resuming from the last complete checkpoint and the schedule fitted before it.
    checkpoint = _last_checkpoint(run_dir / runs.CHECKPOINTS_DIR) if resume else None
    fitted = _fitted_schedule(run_dir) if checkpoint else None
    schedule = CosineSchedule(fitted)
    trainer, time_limit = build_trainer(
        model,
        tokenizer,
        config,
        run_dir,
        ExampleDataset(train_features),
        ExampleDataset(val_loss_features) if val_loss_features else None,
        collate(tokenizer.pad_token_id),
        schedule=schedule,
        fitted=fitted,
        schedule_file=run_dir / _FITTED_SCHEDULE_FILE,
        validation_l2=validation_l2,
        console=console,
        numbers=numbers,
    )
    # A finished run has nothing left to train (the Trainer would take one step more).
    finished = checkpoint is not None and _step(checkpoint) >= trainer.planned_steps()
    if finished and (run_dir / runs.METRICS_FILE).exists():
        if state.is_main_process:
            done = runs.read_run_config(run_dir)
            done.status = "done"
            runs.write_run_config(run_dir, done)
        metrics = safejson.read(run_dir / runs.METRICS_FILE, "training metrics file")
        return TrainingResult(run_dir=run_dir, metrics=metrics, resumed_from=str(checkpoint))

    # Train.
    started = time.perf_counter()
    output = trainer.train(resume_from_checkpoint=str(checkpoint) if checkpoint else None)
    seconds = time.perf_counter() - started
    stopped = time_limit is not None and time_limit.stopped

    # Save the model, the metrics and the run's status.
    metrics = {
        "parameters": parameter_count(model),
        "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "train_frames": len(train_frames),
        "skipped_frames": skipped,
        "steps": trainer.state.global_step,
        "max_steps": trainer.state.max_steps,
        "schedule_steps": schedule.horizon,  # where the learning rate reaches 0 (fitted with fit_to_time)
        "epochs": trainer.state.epoch,
        "train_loss": output.training_loss,
        "train_seconds": seconds,
        "train_tokens_per_second": trainer.tokens_per_second(output, seconds),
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
    tokenizer_config = TokenizerConfig(
        number_split=config.number_split, word_vocab_size=config.word_vocab_size
    ).to_dict()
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
        training={
            **config.to_dict(),
            "data": str(Path(data).resolve()),
            "train_frames": n_frames,
            "skipped_frames": skipped,
        },
    )


def _fitted_schedule(run_dir: Path) -> dict | None:
    """The schedule an earlier invocation fitted this run to (``CosineSchedule.to_dict``), if any."""
    path = run_dir / _FITTED_SCHEDULE_FILE
    return safejson.read(path, "fitted schedule") if path.exists() else None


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


def _step(checkpoint: Path) -> int:
    return int(checkpoint.name.rpartition("-")[2])


def _readable_json(path: Path) -> bool:
    try:
        safejson.read(path, "checkpoint state")
    except GptDriverError:
        return False
    return True


def _spread(items: Sequence, count: int) -> list:
    """``count`` items evenly spaced through ``items`` (consecutive frames are near duplicates)."""
    return even_spread(items, count) if count > 0 else []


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
