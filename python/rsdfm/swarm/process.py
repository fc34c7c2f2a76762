"""What every process of a swarm does around its work: stop on SIGINT/SIGTERM, and report to the launcher.

A child talks to the launcher over its own pipe (never a shared queue: a process killed while writing
to a shared queue would corrupt it for the others). Messages: ``("ready",)`` once it is up (loaded,
subscribed, sending heartbeats), for a UAV ``("flying",)`` once the swarm has assembled, ``("frame", seq)``
after each frame, then ``("done", summary)`` or ``("error", text)``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

Report = Callable[..., None]


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set. Neither raises: a process asked to stop finishes its step,
    then closes what it opened, and a second Ctrl-C cannot cut that short."""
    stop = threading.Event()

    def request_stop(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    return stop


def run_child(name: str, conn: Connection, work: Callable[[threading.Event, Report], dict[str, Any]]) -> None:
    """Run ``work(stop, report)`` in a child process and send its summary (or its failure) home."""
    stop = stop_on_signals()
    logging.basicConfig(level=logging.WARNING, format=f"rsdfm swarm [{name}]: %(message)s", stream=sys.stderr)

    def report(*message: Any) -> None:
        conn.send(message)

    try:
        outcome: tuple[Any, ...] = ("done", work(stop, report))
        status = 0
    except Exception as exc:  # anything the work did not handle is this child's failure, reported home
        outcome, status = ("error", f"{type(exc).__name__}: {exc}"), 1
    with contextlib.suppress(OSError):  # the launcher is gone: nobody is left to tell
        conn.send(outcome)
    conn.close()
    # Everything the work opened is closed by now (its Zenoh session, the recording, files written
    # atomically). Skip the interpreter's teardown of torch and the model, which takes seconds.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
