"""Partial outputs: how atomic writes name their work in progress, and how stale ones are swept.

An output ``OUT`` is written beside itself first, as ``.OUT.partial-PID-...`` (a file or a
directory), and renamed over ``OUT`` when complete; a replaced directory is moved aside as
``.OUT.old-PID`` while the new one takes its place. A process killed in between leaves those
behind. Commands that write ``OUT`` call :func:`sweep_stale_partials` when they start (and those
that write into a folder, :func:`sweep_stale_partials_in`): it removes the partial and retired
outputs of processes that are no longer running (and of unknown ones, written by older versions
without a process id), and leaves a live writer's alone.
"""

from __future__ import annotations

import glob
import os
import shutil
from pathlib import Path


def partial_prefix(target: str | Path) -> str:
    """The name prefix of this process's partial outputs for ``target``."""
    return f".{Path(target).name}.partial-{os.getpid()}-"


def _writer_pid(name: str, marker: str) -> int | None:
    pid = name.rsplit(marker, 1)[1].split("-", 1)[0]
    return int(pid) if pid.isdigit() else None


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


_MARKERS = (".partial-", ".old-")


def _remove_if_stale(entry: Path, marker: str) -> bool:
    pid = _writer_pid(entry.name, marker)
    if pid is not None and _running(pid):
        return False
    if entry.is_dir() and not entry.is_symlink():
        shutil.rmtree(entry, ignore_errors=True)
    else:
        entry.unlink(missing_ok=True)
    return True


def sweep_stale_partials(target: str | Path) -> list[Path]:
    """Remove the partial and retired outputs of ``target`` left by processes no longer running;
    returns what was removed."""
    target = Path(target)
    removed = []
    for marker in _MARKERS:
        for entry in target.parent.glob(f".{glob.escape(target.name)}{marker}*"):
            if _remove_if_stale(entry, marker):
                removed.append(entry)
    return removed


def sweep_stale_partials_in(directory: str | Path) -> list[Path]:
    """The same for every output inside ``directory`` and its subfolders (a run or experiment
    folder, whose records are each written atomically, some in folders of their own); returns what
    was removed."""
    directory = Path(directory)
    removed = []
    for folder, subfolders, files in os.walk(directory):
        for name in [*subfolders, *files]:
            marker = next((m for m in _MARKERS if name.startswith(".") and m in name), None)
            if marker is not None and _remove_if_stale(Path(folder) / name, marker):
                removed.append(Path(folder) / name)
        subfolders[:] = [name for name in subfolders if (Path(folder) / name).exists()]  # not into what was removed
    return removed
