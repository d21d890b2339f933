"""A ledger of what remote language-model calls cost: tokens per request, and money.

The ledger is a JSONL file, one line per request (a prompt's final outcome after its retries).
Lines are appended and flushed as requests finish, so a run that is killed keeps the record of
what it already paid for, and a resumed run appends to the same file. Failed attempts that the
server refused (429, 5xx, timeouts) are not billed by OpenAI and carry no tokens; the line of a
prompt that exhausted its retries records the error.

Prices are per million tokens and configurable: they differ by model and change over time, so
gptdriver ships none and records cost 0 until told.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from gptdriver import safejson
from gptdriver.errors import GptDriverError


@dataclass(frozen=True)
class Prices:
    """US dollars per million tokens, for the prompt (input) and the completion (output)."""

    input_per_million: float = 0.0
    output_per_million: float = 0.0

    def __post_init__(self) -> None:
        if self.input_per_million < 0 or self.output_per_million < 0:
            raise GptDriverError(
                f"prices must be non-negative, got {self.input_per_million} / {self.output_per_million}"
            )

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (prompt_tokens * self.input_per_million + completion_tokens * self.output_per_million) / 1e6


@dataclass(frozen=True)
class LedgerEntry:
    """One request: which model, how many tokens, what it cost, how it went.

    prompt_key identifies the request (model, messages, reasoning flag; see the backend) and text
    is the answer, so that a resumed run answers already-paid prompts from the ledger.
    """

    model: str
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float
    latency_s: float
    attempts: int
    error: str | None = None
    prompt_key: str | None = None
    text: str | None = None
    time_unix: float = field(default_factory=time.time)


@dataclass(frozen=True)
class LedgerSummary:
    """Totals over a ledger's entries."""

    requests: int = 0
    failed: int = 0
    attempts: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    models: tuple[str, ...] = ()

    @staticmethod
    def of(entries: Iterable[LedgerEntry]) -> LedgerSummary:
        entries = list(entries)
        return LedgerSummary(
            requests=len(entries),
            failed=sum(1 for e in entries if e.error is not None),
            attempts=sum(e.attempts for e in entries),
            prompt_tokens=sum(e.prompt_tokens for e in entries),
            completion_tokens=sum(e.completion_tokens for e in entries),
            cost_usd=sum(e.cost_usd for e in entries),
            models=tuple(sorted({e.model for e in entries})),
        )

    def line(self) -> str:
        """One human-readable line, for the end of a run."""
        return (
            f"{self.requests} requests ({self.failed} failed, {self.attempts} attempts), "
            f"{self.prompt_tokens} prompt + {self.completion_tokens} completion tokens, "
            f"${self.cost_usd:.4f} [{', '.join(self.models) or 'no model'}]"
        )

    def to_dict(self) -> dict:
        return asdict(self)


class Ledger:
    """Appends entries to a JSONL file (or only keeps them in memory when ``path`` is None).

    Thread-safe: the OpenAI backend records from its event-loop thread while others may read.
    """

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self._session: list[LedgerEntry] = []
        self._answers: dict[str, LedgerEntry] = {}
        self._lock = threading.Lock()
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            for entry in read_ledger(self.path):
                self._remember(entry)
            # A run killed mid-write leaves a torn last line; start ours on a fresh line.
            if self.path.exists() and self.path.stat().st_size and not self.path.read_bytes().endswith(b"\n"):
                with self.path.open("a", encoding="utf-8") as handle:
                    handle.write("\n")

    def _remember(self, entry: LedgerEntry) -> None:
        if entry.error is None and entry.prompt_key is not None and entry.text is not None:
            self._answers[entry.prompt_key] = entry

    def record(self, entry: LedgerEntry) -> None:
        with self._lock:
            self._session.append(entry)
            self._remember(entry)
            if self.path is not None:
                with self.path.open("a", encoding="utf-8") as handle:
                    handle.write(json.dumps(asdict(entry)) + "\n")

    def answer(self, prompt_key: str) -> LedgerEntry | None:
        """The successful entry for a request, from the file (earlier runs) or this session: what a
        resumed run need not request again."""
        with self._lock:
            return self._answers.get(prompt_key)

    def session_entries(self) -> list[LedgerEntry]:
        """What this process recorded."""
        with self._lock:
            return list(self._session)

    def session_summary(self) -> LedgerSummary:
        return LedgerSummary.of(self.session_entries())

    def file_summary(self) -> LedgerSummary:
        """Totals over the whole file: this process and every earlier (resumed) run."""
        if self.path is None:
            return self.session_summary()
        with self._lock:
            return LedgerSummary.of(read_ledger(self.path))


def read_ledger(path: str | Path) -> list[LedgerEntry]:
    """The entries of a ledger file; a missing file has none.

    A line that is not JSON is a write torn by a killed run and is skipped (its request is simply
    made again); a JSON line that is not an entry is an error naming the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    entries = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = safejson.parse(line, f"{path}:{number}")
        except GptDriverError:
            continue
        try:
            entries.append(LedgerEntry(**record))
        except TypeError as exc:
            raise GptDriverError(f"{path}:{number}: not a ledger entry ({exc})") from None
    return entries
