"""Entry points of the swarm's processes (``multiprocessing`` targets).

They import their work only once :func:`~rsdfm.swarm.process.run_child` has set up the child's signal
handling (a Ctrl-C during the seconds torch takes to import then stops the child cleanly, too), and so
the launcher refers to them without importing torch or the model itself.
"""

from __future__ import annotations

import threading
from multiprocessing.connection import Connection
from typing import Any

from rsdfm.swarm.config import RecorderSpec, UavSpec
from rsdfm.swarm.process import Report, run_child


def uav_process(spec: UavSpec, conn: Connection) -> None:
    def work(stop: threading.Event, report: Report) -> dict[str, Any]:
        from rsdfm.swarm.uav import fly

        return fly(spec, stop, report)

    run_child(f"UAV {spec.uav}", conn, work)


def recorder_process(spec: RecorderSpec, conn: Connection) -> None:
    def work(stop: threading.Event, report: Report) -> dict[str, Any]:
        from rsdfm.swarm.recorder import record

        return record(spec, stop, report)

    run_child("recorder", conn, work)
