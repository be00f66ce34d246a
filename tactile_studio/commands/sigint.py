"""Ctrl-C for the long-running commands: one context manager that routes SIGINT to a handler
(set an event, start a stop) and puts the previous handler back, whatever happens."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def on_ctrl_c(handler: Callable[[int, object], None]) -> Iterator[None]:
    """Call ``handler(signum, frame)`` on SIGINT inside the block. Only the main thread may set
    signal handlers: elsewhere (a command run from a test's worker thread) the block runs as is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
