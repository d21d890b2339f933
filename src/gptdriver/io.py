"""Files that a killed process cannot leave half written, and pickles that cannot run code.

Atomic writes: an output ``OUT`` is written beside itself under a partial name
(``.OUT.partial-PID-...``, see :mod:`gptdriver.partials`), flushed to disk and renamed over ``OUT``,
so a reader sees the old file or the new one, never half of either. A write that fails removes its
partial; one killed outright leaves it for the next command's sweep. Callers turn ``OSError`` into
their own one-line error, naming what they were writing.

Pickles (GPT-Driver's cache and output files) are read with an unpickler that rebuilds numpy
arrays and plain containers only, so a hostile file cannot run code.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import tempfile
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from gptdriver.errors import GptDriverError
from gptdriver.partials import partial_prefix
from gptdriver.safejson import read_bytes

# mkstemp makes files private; the outputs written here are ordinary files, so they get the
# permissions of open(): 0o666 less the umask (read once: setting it is the only way to read it).
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a partial path beside ``path`` to write into (by any writer, e.g. safetensors'
    ``save_file``); when the block ends without an exception, the partial is fsynced and renamed
    over ``path``, else removed. Creates ``path``'s folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=partial_prefix(path), dir=path.parent)
    os.close(handle)
    partial = Path(name)
    try:
        yield partial
        with open(partial, "rb") as written:
            os.fsync(written.fileno())
        os.chmod(partial, 0o666 & ~_UMASK)
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def write_bytes_atomically(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_output`)."""
    with atomic_output(path) as partial:
        partial.write_bytes(data)


def write_text_atomically(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes_atomically(path, text.encode("utf-8"))


def write_json_atomically(path: str | Path, data, *, indent: int | None = 2, allow_nan: bool = True) -> None:
    """Write ``data`` as JSON with a final newline, atomically. ``allow_nan=False`` refuses NaN and
    infinity (``ValueError``), which standard JSON lacks and :mod:`gptdriver.safejson` will not read."""
    write_text_atomically(path, json.dumps(data, indent=indent, allow_nan=allow_nan) + "\n")


# What numpy arrays, numpy scalars and plain containers need to be rebuilt, under numpy 1 and 2.
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"),
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
}


class _ArraysOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in _ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(
                f"refusing to load {module}.{name}: only numpy arrays and containers are allowed"
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # numpy 2 reading numpy.core.* names
            return super().find_class(module, name)


def load_pickle(path: str | Path, what: str = "pickle"):
    """Load a pickle of numpy arrays and containers; every failure is a one-line GptDriverError."""
    path = Path(path)
    data = read_bytes(path, what)
    try:
        return _ArraysOnlyUnpickler(io.BytesIO(data)).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError, IndexError) as exc:
        raise GptDriverError(f"{path}: corrupt or truncated {what} ({type(exc).__name__}: {exc})") from None
