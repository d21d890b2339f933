"""Running the server: in the foreground (``gptdriver serve``) or in a background thread.

:class:`ServerThread` starts uvicorn on a free port of a loopback address and stops it on exit,
for tests, benchmarks and notebooks::

    with ServerThread(create_app(backend)) as server:
        client = OpenAI(base_url=server.base_url + "/v1", api_key="unused")
"""

from __future__ import annotations

import ctypes
import ipaddress
import socket
import sys
import threading
import time

from fastapi import FastAPI

from gptdriver.errors import GptDriverError

LOOPBACK = "127.0.0.1"
_M_MMAP_THRESHOLD = -3  # from glibc's <malloc.h>
LARGE_BUFFER_BYTES = 1 << 20


def bound_heap_growth() -> None:
    """Give buffers of 1 MiB and more back to the system when they are freed (glibc only).

    glibc raises its mmap threshold after a large buffer is freed (up to 32 MiB), so the next large
    request bodies and their parsed copies come from the heap, which it keeps: oversized requests
    grew the server's RSS, and it stayed grown. A fixed threshold keeps large buffers mapped, and
    RSS flat (docs/reliability.md has the load benchmark's numbers).
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, LARGE_BUFFER_BYTES)
    except (OSError, AttributeError):
        pass  # not glibc: its allocator has its own policy


class ServerThread:
    """uvicorn serving ``app`` from a daemon thread on ``host:port`` (port 0 picks a free one).

    startup_timeout_s bounds the wait for the server to come up; shutdown_timeout_s bounds the
    wait for requests still running when it stops (slow ones are then cut off).
    """

    def __init__(
        self,
        app: FastAPI,
        host: str = LOOPBACK,
        port: int = 0,
        startup_timeout_s: float = 15.0,
        shutdown_timeout_s: float = 3.0,
    ):
        self.app = app
        self.host = host
        self.requested_port = port
        self.startup_timeout_s = startup_timeout_s
        self.shutdown_timeout_s = shutdown_timeout_s
        self.port: int | None = None
        self._server = None
        self._thread: threading.Thread | None = None

    @property
    def base_url(self) -> str:
        if self.port is None:
            raise RuntimeError("the server is not running")
        return f"http://{self.host}:{self.port}"

    def __enter__(self) -> ServerThread:
        import uvicorn

        bound_heap_growth()
        listener = listen(self.host, self.requested_port)
        self.port = listener.getsockname()[1]
        config = uvicorn.Config(
            self.app,
            log_level="warning",
            timeout_graceful_shutdown=self.shutdown_timeout_s,
            access_log=False,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [listener]}, name="gptdriver-server", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + self.startup_timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self._stop()
                listener.close()
                raise GptDriverError(f"the server on {self.host}:{self.port} did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop()

    def _stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=self.shutdown_timeout_s + 10)
        self._thread = None
        self.port = None


def is_loopback(host: str) -> bool:
    """Whether ``host`` serves this machine only (127.0.0.0/8, ::1, localhost)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


def listen(host: str, port: int) -> socket.socket:
    """A bound socket for uvicorn (port 0: a free one); a taken port or a bad address is the
    user's to fix. Binding before loading a model reports those at once."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP explicitly: asyncio only sets TCP_NODELAY on connections of such sockets, and
    # without it every response waits ~40 ms on Nagle and delayed ACKs.
    listener = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind((host, port))
    except OSError as exc:
        listener.close()
        raise GptDriverError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    return listener


def serve(app: FastAPI, listener: socket.socket) -> None:
    """Serve on a socket from :func:`listen`, in the foreground, until interrupted (Ctrl+C)."""
    import uvicorn

    bound_heap_growth()
    uvicorn.Server(uvicorn.Config(app, log_level="info")).run(sockets=[listener])
