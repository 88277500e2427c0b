"""Ctrl-C during a k-d tree query waits for the query's end, so that the process can stop cleanly.

SciPy runs a query with ``workers`` in threads that the main thread joins one after the other. A
KeyboardInterrupt raised between two joins left the other threads running inside the tree while the
interpreter shut down and freed it: a segfault (issue 36). Blocking the signal is not enough: another
thread catches it and Python still raises it in the main thread at its next line. So for the query's
duration SIGINT only takes note, and the KeyboardInterrupt comes once every thread is done.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def sigint_deferred() -> Iterator[None]:
    """Delay a Ctrl-C to the end of the block (signal handlers live in the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if received and callable(previous):
        previous(signal.SIGINT, None)  # Python's default handler raises KeyboardInterrupt
