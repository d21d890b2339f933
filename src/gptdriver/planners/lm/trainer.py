"""The Hugging Face ``Trainer`` as a training run drives it: the loss, the learning-rate schedule,
the validation L2 at each evaluation, and the callbacks (progress bar, time limit).

:func:`~gptdriver.planners.lm.training.train_language_model` prepares the data and the model and
builds the Trainer with :func:`build_trainer`. This module imports torch and transformers at the
top, so it is imported only once a training starts.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from transformers import Trainer, TrainerCallback, TrainingArguments
from transformers.integrations import TensorBoardCallback
from transformers.trainer_callback import PrinterCallback, ProgressCallback

from gptdriver.frames.types import Frame
from gptdriver.language.prompts import PromptEncoder
from gptdriver.planners.lm import run as runs
from gptdriver.planners.lm.number_loss import NumberVocabulary, number_token_loss

# ---------------------------------------------------------------------------------------------
# The learning-rate schedule
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# The loss and the evaluations
# ---------------------------------------------------------------------------------------------


class ValidationL2:
    """The mean L2 (metres, over frames and the 6 steps) of a few validation frames planned with the
    weights being trained. Decoding is constrained, so every frame that fits the model has a
    trajectory. The planner is built at the first evaluation, over the model the Trainer trains."""

    def __init__(
        self, frames: Sequence[Frame], tokenizer, encoder: PromptEncoder, reasoning: bool, max_new_tokens: int
    ):
        self.frames = list(frames)
        self.tokenizer, self.encoder, self.reasoning = tokenizer, encoder, reasoning
        self.max_new_tokens = max_new_tokens
        self.planner = None

    def __call__(self, model) -> float:
        from gptdriver.frames.geometry import l2_per_step
        from gptdriver.planners.lm.decoding import DecodingConfig
        from gptdriver.planners.lm.local_backend import LocalBackend
        from gptdriver.planners.lm.planner import LanguageModelPlanner

        if self.planner is None:
            decoding = DecodingConfig(batch_size=len(self.frames), max_new_tokens=self.max_new_tokens)
            backend = LocalBackend(model, self.tokenizer, decoding)
            # The model's own L2 selects checkpoints: no self-reflection in between.
            self.planner = LanguageModelPlanner(backend, self.encoder, reasoning=self.reasoning, reflection=False)
        self.planner.backend.weights_changed()
        plans = self.planner.plan([f.observation for f in self.frames])
        pairs = [(p.trajectory, f.truth.future) for p, f in zip(plans, self.frames) if p.trajectory is not None]
        if not pairs:  # every prompt was too long for the model
            return float("nan")
        planned, truth = (np.array(side, dtype=np.float64) for side in zip(*pairs))
        return float(l2_per_step(planned, truth).mean())


class SFTTrainer(Trainer):
    """The Trainer on our schedule, with the number loss added to the train loss, and the validation
    L2 at each evaluation.

    schedule: the learning rate's (a function of its horizon, which fit_to_time moves).
    numbers, number_loss_weight: the tokenizer's digit tokens and the number loss's weight, where
        the train loss scores the trajectory's numbers (:mod:`~gptdriver.planners.lm.number_loss`).
    validation_l2: what each evaluation adds as ``eval_l2``; None: no L2.
    """

    def __init__(
        self,
        *args,
        schedule: CosineSchedule,
        numbers: NumberVocabulary | None = None,
        number_loss_weight: float = 0.0,
        validation_l2: ValidationL2 | None = None,
        **kwargs,
    ):
        super().__init__(*args, **kwargs)
        self.schedule = schedule
        self.numbers, self.number_loss_weight = numbers, number_loss_weight
        self.validation_l2 = validation_l2
        self.eval_seconds = 0.0  # time spent evaluating, left out of the training throughput
        self.tokens_at_start = 0  # tokens seen when this invocation began (a resume restores the count)

    def create_scheduler(self, num_training_steps, optimizer=None):
        from torch.optim.lr_scheduler import LambdaLR

        if self.lr_scheduler is None:
            self.schedule.start(num_training_steps)
            self.lr_scheduler = LambdaLR(optimizer or self.optimizer, lambda step: self.schedule.factor(step))
        return self.lr_scheduler

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        classes, scales = inputs.pop("number_classes", None), inputs.pop("number_scales", None)
        if classes is None:  # plain (and the validation loss): the Trainer's own loss
            return super().compute_loss(model, inputs, return_outputs, num_items_in_batch)
        loss, outputs = super().compute_loss(model, inputs, True, num_items_in_batch)
        number_loss = self.number_loss_weight * number_token_loss(
            outputs.logits, inputs["labels"], classes, scales, self.numbers, num_items_in_batch
        )
        if self.args.average_tokens_across_devices and num_items_in_batch is not None:
            number_loss = number_loss * self.accelerator.num_processes  # as the Trainer scales its own loss
        loss = loss + number_loss
        return (loss, outputs) if return_outputs else loss

    def evaluate(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            metrics = super().evaluate(*args, **kwargs)
            if self.validation_l2 is not None and self.is_world_process_zero():
                extra = {"eval_l2": self.validation_l2(self.accelerator.unwrap_model(self.model))}
                self.log(extra)
                metrics.update(extra)
            return metrics
        finally:
            self.eval_seconds += time.perf_counter() - started

    def planned_steps(self) -> int:
        """The optimizer steps this Trainer will run to (per process), as it counts them."""
        if self.args.max_steps > 0:
            return self.args.max_steps
        per_epoch = max(1, len(self.get_train_dataloader()) // self.args.gradient_accumulation_steps)
        return math.ceil(self.args.num_train_epochs * per_epoch)

    def tokens_per_second(self, output, seconds: float) -> float:
        """Tokens trained per second of this invocation, evaluations left out (after a resume the
        Trainer's count includes the tokens of the earlier invocations)."""
        seen = self.state.num_input_tokens_seen - self.tokens_at_start
        training_seconds = output.metrics.get("train_runtime", seconds) - self.eval_seconds
        return seen / max(training_seconds, 1e-9)


# ---------------------------------------------------------------------------------------------
# The callbacks
# ---------------------------------------------------------------------------------------------


class TokensAtStart(TrainerCallback):
    """Tell the trainer how many tokens it had seen when this invocation began (restored from a
    checkpoint when resuming), so its throughput counts this invocation's alone."""

    def __init__(self, trainer: SFTTrainer):
        self.trainer = trainer

    def on_train_begin(self, args, state, control, **kwargs):
        self.trainer.tokens_at_start = state.num_input_tokens_seen


def _clock() -> float:
    return time.monotonic()


class TimeLimit(TrainerCallback):
    """Ask the Trainer to save and stop once ``seconds`` of this invocation have passed.

    With a ``schedule`` to fit, each step also refits the schedule's end to the deadline from the
    speed so far (evaluations included), and the run ends, finished, where its schedule does; each
    checkpoint then writes the fitted schedule to ``schedule_file``, for a resume to keep.
    With ``evaluate``, the step it stops at is evaluated too: evaluations are spaced on the steps
    the run planned, so one fitted to a fraction of them might otherwise end without any, or with
    a val loss from long before its last weights."""

    def __init__(
        self,
        seconds: float,
        schedule: CosineSchedule | None = None,
        schedule_file: Path | None = None,
        evaluate: bool = False,
    ):
        self.seconds = seconds
        self.schedule, self.schedule_file = schedule, schedule_file
        self.evaluate = evaluate
        self.stopped = False  # stopped by the time limit, before the run's last step
        self.started = self.first_step = 0

    def _stop(self, control) -> None:
        control.should_training_stop = True
        control.should_save = True
        control.should_evaluate = control.should_evaluate or self.evaluate

    def on_train_begin(self, args, state, control, **kwargs):
        self.started, self.first_step = _clock(), state.global_step

    def on_step_end(self, args, state, control, **kwargs):
        elapsed = _clock() - self.started
        if self.schedule is not None:
            done = state.global_step - self.first_step
            horizon = self.schedule.fit(state.global_step, done / max(elapsed, 1e-9), self.seconds - elapsed)
            self.schedule.horizon = _same_on_every_process(horizon)
            if state.global_step >= self.schedule.horizon:
                self._stop(control)
                return
        if elapsed > self.seconds and state.global_step < state.max_steps:
            self._stop(control)
            self.stopped = True

    def on_save(self, args, state, control, **kwargs):
        if self.schedule is not None and state.is_world_process_zero:
            self.schedule_file.write_text(json.dumps(self.schedule.to_dict()) + "\n")


def _same_on_every_process(value: int) -> int:
    """The first process's ``value`` (one number for all processes of a distributed run)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


class RichProgress(TrainerCallback):
    """A rich progress bar with the latest train loss, validation loss and validation L2; its total
    follows the schedule's horizon, which moves with a schedule fitted to the time."""

    def __init__(self, console, schedule: CosineSchedule):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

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
        self.schedule = schedule
        self.task = None
        self.latest: dict[str, float] = {}

    def on_train_begin(self, args, state, control, **kwargs):
        if state.is_world_process_zero:
            self.progress.start()
            self.task = self.progress.add_task(
                "train", total=self.schedule.horizon or state.max_steps, completed=state.global_step, metrics=""
            )

    def on_step_end(self, args, state, control, **kwargs):
        if self.task is not None:
            self.progress.update(self.task, completed=state.global_step, total=self.schedule.horizon)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if self.task is None or not logs:
            return
        for key, label in (("loss", "loss"), ("eval_loss", "val loss"), ("eval_l2", "val L2")):
            if key in logs:
                self.latest[label] = logs[key]
        text = "  ".join(f"{label} {value:.3f}" for label, value in self.latest.items())
        self.progress.update(self.task, metrics=text)

    def on_train_end(self, args, state, control, **kwargs):
        if self.task is not None:
            self.progress.update(self.task, completed=state.global_step, total=self.schedule.horizon)
            self.progress.stop()


# ---------------------------------------------------------------------------------------------
# The Trainer of a run
# ---------------------------------------------------------------------------------------------


def build_trainer(
    model,
    tokenizer,
    config,
    run_dir: Path,
    train_dataset,
    val_dataset,
    collator,
    *,
    schedule: CosineSchedule,
    fitted: dict | None,
    schedule_file: Path,
    validation_l2: ValidationL2 | None,
    console,
    numbers: NumberVocabulary | None = None,
) -> tuple[SFTTrainer, TimeLimit | None]:
    """The Trainer of a run of ``config`` (a resolved :class:`~gptdriver.planners.lm.training.TrainingConfig`)
    and its time limit (None without ``max_minutes``).

    train_dataset, val_dataset: the examples (val None: no evaluation loss); collator: their batcher.
    fitted: the schedule an earlier invocation of this run fitted to its time (resuming), which
        ``schedule`` was made from; its step count bounds the run.
    schedule_file: where a schedule fitted to the time is saved at each checkpoint.
    numbers: the tokenizer's digit tokens, where the train loss scores the trajectory's numbers."""
    steps_per_epoch = math.ceil(len(train_dataset) / config.batch_size)
    total_steps = config.max_steps or max(1, math.ceil(steps_per_epoch * config.epochs))
    interval = max(1, total_steps // config.evaluations)
    has_val = val_dataset is not None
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
    time_limit = None
    if config.max_minutes:
        fitting = schedule if config.fit_to_time else None
        time_limit = TimeLimit(config.max_minutes * 60, fitting, schedule_file, evaluate=has_val)
    tensorboard = TensorBoardCallback()
    tensorboard.logging_dir = str(run_dir / runs.LOGS_DIR)
    trainer = SFTTrainer(
        model=model,
        args=arguments,
        data_collator=collator,
        train_dataset=train_dataset,
        eval_dataset=val_dataset,
        processing_class=tokenizer,
        callbacks=[tensorboard, RichProgress(console, schedule)] + ([time_limit] if time_limit else []),
        schedule=schedule,
        numbers=numbers,
        number_loss_weight=config.number_loss_weight,
        validation_l2=validation_l2,
    )
    for default in (PrinterCallback, ProgressCallback):
        trainer.remove_callback(default)
    trainer.add_callback(TokensAtStart(trainer))
    return trainer, time_limit
