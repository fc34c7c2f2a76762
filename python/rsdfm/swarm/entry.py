"""Entry points of the swarm's processes (``multiprocessing`` targets).

They import their work when they run, in the child: the launcher refers to them without importing torch
or the model, so it starts the children at once.
"""

from __future__ import annotations

from multiprocessing.connection import Connection

from rsdfm.swarm.config import RecorderSpec, UavSpec
from rsdfm.swarm.process import run_child


def uav_process(spec: UavSpec, conn: Connection) -> None:
    from rsdfm.swarm.uav import fly

    run_child(f"UAV {spec.uav}", conn, lambda stop, report: fly(spec, stop, report))


def recorder_process(spec: RecorderSpec, conn: Connection) -> None:
    from rsdfm.swarm.recorder import record

    run_child("recorder", conn, lambda stop, report: record(spec, stop, report))
