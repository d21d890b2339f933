"""Worker processes that die with their parent.

``simulate``, ``import commonroad`` and ``closed-loop`` run their scenes in a pool of spawned worker
processes. A parent killed by a signal it cannot handle (``kill -9``, or ``kill -TERM``, which
Python does not turn into an exception) runs no cleanup, so its workers, each a whole interpreter
with highway-env loaded, would be reparented to PID 1 and live on. Every worker of
:func:`process_pool` therefore watches its parent:

* on Linux the kernel sends it SIGKILL the moment its parent dies (``PR_SET_PDEATHSIG``; strictly,
  the moment the parent's thread that started it ends, so start the pool's processes from a thread
  that outlives them);
* elsewhere, and as a second line on Linux, a daemon thread checks every half second that its
  parent is still the process that started it, and exits when not.

multiprocessing's resource tracker, the pool's other helper process, exits by itself once the
parent and the workers have closed its pipe.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

PARENT_CHECK_S = 0.5
_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def process_pool(workers: int, initializer: Callable | None = None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes (fresh interpreters: no simulator or torch state
    leaks in from the parent) that die with this process; ``initializer(*initargs)`` runs in each."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_start_worker,
        initargs=(os.getpid(), initializer, initargs),
    )


def _start_worker(parent_pid: int, initializer: Callable | None, initargs: tuple) -> None:
    die_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


def die_with_parent(parent_pid: int) -> None:
    """Make this process exit when ``parent_pid``, its parent, dies (see the module docstring)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl: the watching thread below still ends us
    if os.getppid() != parent_pid:  # the parent died before we could ask to follow it
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="gptdriver-parent-watch", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_CHECK_S)
    os._exit(1)
