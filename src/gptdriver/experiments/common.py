"""What every experiment shares: its settings record, resumable per-cell results, names on disk.

An experiment directory::

    OUT/
      experiment.json   the experiment's name and the settings its results depend on
      runs/...          one JSON per finished cell (a method at a fraction, a model on a split, ...)

Cells are written atomically as soon as they are done, so a killed run loses at most the cell in
flight; a rerun into the same OUT reads the finished cells and computes only the others. Rerunning
with settings that change the numbers (another seed, dataset or convention) is refused rather than
mixing incomparable cells.
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from gptdriver import safejson
from gptdriver.errors import GptDriverError
from gptdriver.reports.report import write_json

SETTINGS_FILE = "experiment.json"
RUNS_DIR = "runs"


# Recorded in an experiment's settings where local planners weigh their meta actions
# (:mod:`gptdriver.planners.lm.meta_mixture`), so that plans made before they did do not mix in.
WEIGHED = "weighed"


def check_settings(out: Path, experiment: str, settings: Mapping, has_results: Callable[[], bool]) -> None:
    """Record ``settings`` in ``out``; on a rerun, refuse settings that differ from those of the
    results already there. ``has_results`` says whether any are (without, the new settings replace
    the old: a run that failed before its first result leaves nothing to mix)."""
    path = out / SETTINGS_FILE
    record = {"experiment": experiment, "settings": json.loads(json.dumps(dict(settings)))}
    if path.exists():
        previous = safejson.read(path, "experiment settings file (delete it to start over)")
        if not isinstance(previous, dict) or previous.get("experiment") != experiment:
            found = previous.get("experiment") if isinstance(previous, dict) else None
            raise GptDriverError(f"{out} holds a {found!r} experiment, not {experiment!r}; choose another --out")
        changed = _differences(previous.get("settings") or {}, record["settings"])
        if not changed:
            return
        if has_results():
            changes = ", ".join(f"{key}: {old!r} -> {new!r}" for key, old, new in changed)
            raise GptDriverError(
                f"{out} was run with other settings ({changes}); its results would not compare: "
                "use another --out, or delete it to start over"
            )
    elif out.exists() and not out.is_dir():
        raise GptDriverError(f"{out} is a file; --out takes a directory")
    elif out.is_dir() and any(out.iterdir()):
        raise GptDriverError(f"{out} exists and holds no gptdriver experiment; choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GptDriverError(f"cannot create {out}: {exc.strerror or exc}") from None
    write_json(path, record)


def _differences(old, new, prefix: str = "") -> list[tuple[str, object, object]]:
    """(dotted key, old, new) of every setting that differs, nested dicts compared key by key.

    A key on one side only counts as None on the other: an option added to gptdriver later, at its
    default None, leaves older results comparable."""
    if isinstance(old, dict) and isinstance(new, dict):
        found = []
        for key in sorted(set(old) | set(new)):
            found += _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        return found
    return [] if old == new else [(prefix.rstrip("."), old, new)]


class CellStore:
    """Finished cells as JSON files under ``OUT/runs``: ``load`` the done ones, ``save`` each new one."""

    def __init__(self, out: Path):
        self.root = out / RUNS_DIR

    def directory(self, *parts: str) -> Path:
        """The directory of a cell (its predictions, models and result live there)."""
        path = self.root.joinpath(*parts)
        path.mkdir(parents=True, exist_ok=True)
        return path

    def result_path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts) / "result.json"

    def load(self, *parts: str) -> dict | None:
        """The cell's stored record, or None when it is not done yet."""
        path = self.result_path(*parts)
        if not path.exists():
            return None
        record = safejson.read(path, "cell record (delete it and rerun to redo the cell)")
        if not isinstance(record, dict):
            raise GptDriverError(f"{path}: expected a JSON object; delete it and rerun to redo the cell")
        return record

    def any_results(self) -> bool:
        return self.root.is_dir() and any(self.root.rglob("result.json"))

    def save(self, record: Mapping, *parts: str) -> Path:
        path = self.result_path(*parts)
        write_json(path, dict(record))
        return path


def fraction_key(fraction: float) -> str:
    """The directory name of a training fraction: ``fraction-0.1``."""
    return f"fraction-{fraction:g}"


def fraction_label(fraction: float) -> str:
    """A fraction as the paper writes it: ``1%``, ``10%``, ``0.5%``."""
    return f"{100 * fraction:g}%"


def parse_fractions(text: str) -> tuple[float, ...]:
    """``"0.01,0.1,1"`` as sorted distinct fractions in (0, 1]; a clear error for anything else."""
    values = []
    for piece in text.split(","):
        piece = piece.strip()
        try:
            value = float(piece)
        except ValueError:
            raise GptDriverError(f"--fractions: {piece!r} is not a number; give e.g. 0.01,0.1,0.5,1.0") from None
        if not 0.0 < value <= 1.0:
            raise GptDriverError(f"--fractions: {value:g} is not in (0, 1]; fractions are shares of the train scenes")
        values.append(value)
    return tuple(sorted(set(values)))


def file_name(text: str) -> str:
    """``text`` made safe as one path component (frame tokens, model names)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "unnamed"


@contextlib.contextmanager
def progress_counter(console, description: str, total: int) -> Iterator[Callable[[int], None]]:
    """A transient rich progress bar on ``console`` (nothing without one); yields ``advance(n)``."""
    if console is None:
        yield lambda n: None
        return
    from rich.progress import Progress

    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n: progress.advance(task, n)
