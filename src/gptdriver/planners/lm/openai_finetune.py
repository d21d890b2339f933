"""Fine-tuning through the OpenAI API, as the paper did: export, upload, create the job, poll.

Everything the run learns is recorded in ``RUN/openai_job.json`` as soon as it is known (the
exported file, the uploaded file id, the job id, its status, the fine-tuned model id), so the
command is resumable at every step: a rerun never uploads twice or starts a second job, it polls
the recorded job. A crash between creating the job and recording it is covered too: before
creating a job we look for one already training on our uploaded file.

The API key comes from ``OPENAI_API_KEY`` only and never reaches the record or the log.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from gptdriver import safejson
from gptdriver.errors import GptDriverError
from gptdriver.io import write_text_atomically
from gptdriver.partials import sweep_stale_partials_in
from gptdriver.planners.lm.openai_backend import redact, resolve_api_key

JOB_FILE = "openai_job.json"
TRAINING_FILE = "train.jsonl"
TERMINAL_STATUSES = ("succeeded", "failed", "cancelled")


@dataclass(frozen=True)
class OpenAIFinetuneConfig:
    """What defines a fine-tuning run; a rerun with other settings is refused, not mixed in."""

    data: str
    model: str
    split: str = "train"
    fraction: float = 1.0
    seed: int = 0
    suffix: str | None = None
    n_epochs: int | None = None  # None lets OpenAI choose
    reasoning: bool = True
    # PromptConfig's keyword arguments: planning with the tuned model must prompt the same way.
    prompt: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 < self.fraction <= 1:
            raise GptDriverError(f"--fraction must be in (0, 1], got {self.fraction}")
        if self.n_epochs is not None and self.n_epochs < 1:
            raise GptDriverError(f"--n-epochs must be at least 1, got {self.n_epochs}")
        if self.suffix is not None and not 0 < len(self.suffix) <= 64:
            raise GptDriverError(f"--suffix must have 1 to 64 characters, got {len(self.suffix)}")


@dataclass
class JobRecord:
    """The state of a run, as written to ``RUN/openai_job.json``."""

    settings: OpenAIFinetuneConfig
    examples: int | None = None
    training_tokens: int | None = None  # estimated tokens per epoch (cl100k_base)
    training_file_id: str | None = None
    job_id: str | None = None
    status: str | None = None
    trained_tokens: int | None = None
    fine_tuned_model: str | None = None
    error: str | None = None
    updated_unix: float = field(default_factory=time.time)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @staticmethod
    def load(path: Path) -> JobRecord:
        record = safejson.read(path, "fine-tuning record (move it away to start afresh)")
        try:
            return JobRecord(**{**record, "settings": OpenAIFinetuneConfig(**record["settings"])})
        except (KeyError, TypeError) as exc:
            raise GptDriverError(f"{path}: not a fine-tuning record ({exc}); move it away to start afresh") from None


class _Run:
    """One run directory: its record, saved atomically after every change."""

    def __init__(self, out: Path, record: JobRecord):
        self.out = out
        self.record = record

    @property
    def training_path(self) -> Path:
        return self.out / TRAINING_FILE

    def save(self, **changes: Any) -> None:
        for name, value in changes.items():
            setattr(self.record, name, value)
        self.record.updated_unix = time.time()
        write_text_atomically(self.out / JOB_FILE, self.record.to_json() + "\n")


def finetune_openai(
    settings: OpenAIFinetuneConfig,
    out: str | Path,
    *,
    base_url: str | None = None,
    wait: bool = True,
    poll_seconds: float = 30.0,
    max_wait_s: float = 7 * 24 * 3600.0,
    echo: Callable[[str], None] = print,
) -> JobRecord:
    """Export, upload, create and (with ``wait``) poll a fine-tuning job; resumes a recorded one.

    Returns the record; raises GptDriverError when the job fails or is cancelled, or when
    ``max_wait_s`` passes first (rerun to keep polling).
    """
    import openai

    out = Path(out)
    sweep_stale_partials_in(out)
    key = resolve_api_key(base_url)
    run = _Run(out, _resume_or_start(out, settings, echo))
    # The SDK's own retries (with backoff) cover rate limits and server errors here.
    with openai.OpenAI(api_key=key, base_url=base_url, max_retries=5, timeout=120.0) as client:
        try:
            return _drive(client, run, wait, poll_seconds, max_wait_s, echo)
        except GptDriverError as exc:
            raise GptDriverError(redact(str(exc), key)) from None
        except openai.OpenAIError as exc:
            raise GptDriverError(f"OpenAI API: {redact(str(exc), key)}") from None


def _resume_or_start(out: Path, settings: OpenAIFinetuneConfig, echo: Callable[[str], None]) -> JobRecord:
    path = out / JOB_FILE
    if not path.exists():
        return JobRecord(settings=settings)
    record = JobRecord.load(path)
    if record.settings != settings:
        theirs, ours = asdict(record.settings), asdict(settings)
        differences = ", ".join(f"{k}: {theirs[k]!r} recorded, {ours[k]!r} now" for k in ours if theirs[k] != ours[k])
        raise GptDriverError(f"{path} records a run with other settings ({differences}); choose another --out")
    echo(f"resuming the run recorded in {path}")
    return record


def _drive(client: Any, run: _Run, wait: bool, poll_seconds: float, max_wait_s: float, echo) -> JobRecord:
    record = run.record
    if record.status in TERMINAL_STATUSES:
        return _finish(run, echo)
    if record.training_file_id is None:
        if record.examples is None or not run.training_path.exists():
            _export(run, echo)
        with run.training_path.open("rb") as handle:
            uploaded = client.files.create(file=handle, purpose="fine-tune")
        run.save(training_file_id=uploaded.id)
        echo(f"uploaded {run.training_path} as {uploaded.id}")
    if record.job_id is None:
        job = _job_on_file(client, record.training_file_id) or _create_job(client, record)
        run.save(job_id=job.id, status=job.status)
        echo(f"fine-tuning job {job.id} on {record.settings.model}: {job.status}")
    if not wait:
        echo(f"not waiting; rerun the same command to poll job {record.job_id}")
        return record
    _poll(client, run, poll_seconds, max_wait_s, echo)
    return _finish(run, echo)


def _export(run: _Run, echo) -> None:
    from gptdriver.dataset import load_dataset
    from gptdriver.language.export import export_chat_jsonl, training_frames
    from gptdriver.language.prompts import PromptConfig, PromptEncoder
    from gptdriver.language.tokens import load_tokenizer
    from gptdriver.planners.lm.run import without_retired

    settings = run.record.settings
    try:
        encoder = PromptEncoder(PromptConfig(**without_retired(settings.prompt, run.out / JOB_FILE)))
    except TypeError as exc:
        raise GptDriverError(f"{run.out / JOB_FILE}: bad prompt settings ({exc})") from None
    frames = training_frames(load_dataset(settings.data), settings.split, settings.fraction, settings.seed)
    if not frames:
        raise GptDriverError(f"{settings.data}: split {settings.split!r} has no frames to fine-tune on")
    summary = export_chat_jsonl(
        frames,
        run.training_path,
        fmt="openai",
        encoder=encoder,
        reasoning=settings.reasoning,
        tokenizer=load_tokenizer(),
        overwrite=True,  # our own file in our own run directory, from an earlier, interrupted try
    )
    if summary.examples == 0:
        raise GptDriverError(f"{settings.data}: no frame of split {settings.split!r} has a complete human future")
    run.save(examples=summary.examples, training_tokens=summary.tokens.total if summary.tokens else None)
    echo(
        f"exported {summary.examples} examples from {summary.scenes} scenes to {run.training_path}"
        + (f" (~{summary.tokens.total} tokens per epoch)" if summary.tokens else "")
    )


def _job_on_file(client: Any, file_id: str) -> Any | None:
    """A job already training on ``file_id``: one we created but could not record."""
    for job in client.fine_tuning.jobs.list(limit=100).data:
        if job.training_file == file_id and job.status != "cancelled":
            return job
    return None


def _create_job(client: Any, record: JobRecord) -> Any:
    settings = record.settings
    hyperparameters = {"n_epochs": settings.n_epochs} if settings.n_epochs is not None else {}
    options: dict[str, Any] = {"seed": settings.seed}
    if settings.suffix is not None:
        options["suffix"] = settings.suffix
    return client.fine_tuning.jobs.create(
        model=settings.model,
        training_file=record.training_file_id,
        method={"type": "supervised", "supervised": {"hyperparameters": hyperparameters}},
        **options,
    )


def _poll(client: Any, run: _Run, poll_seconds: float, max_wait_s: float, echo) -> None:
    record = run.record
    deadline = time.monotonic() + max_wait_s
    seen_events: set[str] = set()
    while True:
        job = client.fine_tuning.jobs.retrieve(record.job_id)
        for event in reversed(client.fine_tuning.jobs.list_events(record.job_id, limit=20).data):
            if event.id not in seen_events:
                seen_events.add(event.id)
                echo(f"  {event.message}")
        error = getattr(job.error, "message", None) if job.error else None
        if job.status != record.status or job.trained_tokens != record.trained_tokens:
            echo(
                f"job {job.id}: {job.status}" + (f", {job.trained_tokens} tokens trained" if job.trained_tokens else "")
            )
        run.save(
            status=job.status, trained_tokens=job.trained_tokens, fine_tuned_model=job.fine_tuned_model, error=error
        )
        if job.status in TERMINAL_STATUSES:
            return
        if time.monotonic() + poll_seconds > deadline:
            raise GptDriverError(f"job {job.id} is still {job.status}; rerun the same command to keep polling")
        time.sleep(poll_seconds)


def _finish(run: _Run, echo) -> JobRecord:
    record = run.record
    if record.status == "succeeded":
        echo(f"fine-tuned model: {record.fine_tuned_model}  (plan with --model openai:{record.fine_tuned_model})")
        return record
    raise GptDriverError(
        f"fine-tuning job {record.job_id} {record.status}" + (f": {record.error}" if record.error else "")
    )
