"""Ends the processes of a local Ray cluster when the run that started it dies (``kill -9`` included).

Ray ties its raylet and GCS to the driver that starts them, but the processes the raylet starts (the
dashboard and runtime-env agents, workers, some in their own process group) lose their parent with it
and linger for tens of seconds. The local pool's workers watch their driver themselves
(:func:`solnav.pipeline.executors.die_with_driver`); Ray's cannot be given that code, so a small
watcher process, started before ``ray.init``, does it for them::

    python -m solnav.pipeline.reaper DRIVER_PID

While the driver lives, the watcher records every process below it (pid and start time, so a reused
pid is never mistaken for one of them) and the Ray session their command lines name. When the driver
is gone it kills those that are still running, their children, and any process that names the same
session on its command line or carries one of their pids in ``RAY_RAYLET_PID`` (a worker started
between two looks), then exits. When the run ends normally it stops the watcher with ``SIGTERM``, and
the watcher kills what of the cluster ``ray.shutdown`` left behind.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import time

import psutil

POLL_S = 0.2
"""How often the watcher looks at the driver and its descendants."""
SESSION = re.compile(r"session_\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d_\d+_\d+")
"""A Ray session name (``session_2025-01-31_12-00-00_123456_789``): unique to one cluster."""


def _descendants(driver: psutil.Process, seen: dict[int, float], sessions: set[str]) -> None:
    me = os.getpid()
    for p in driver.children(recursive=True):
        if p.pid == me or p.pid in seen:
            continue
        try:
            seen[p.pid] = p.create_time()
            sessions.update(SESSION.findall(" ".join(p.cmdline())))
        except psutil.Error:
            continue


def _ours(p: psutil.Process, sessions: set[str], pids: set[str]) -> bool:
    """Whether ``p`` belongs to the cluster (its session on its command line, or its raylet's pid)."""
    try:
        line = " ".join(p.cmdline())
        if any(s in line for s in sessions):
            return True
        return p.environ().get("RAY_RAYLET_PID") in pids
    except psutil.Error:
        return False


def _victims(seen: dict[int, float], sessions: set[str]) -> list[psutil.Process]:
    alive: dict[int, psutil.Process] = {}
    for pid, started in seen.items():
        try:
            p = psutil.Process(pid)
            if p.create_time() == started:
                alive[pid] = p
        except psutil.Error:
            continue
    for p in list(alive.values()):
        try:
            alive.update({c.pid: c for c in p.children(recursive=True)})
        except psutil.Error:
            continue
    pids = {str(pid) for pid in seen}
    for p in psutil.process_iter():
        if p.pid not in alive and p.pid != os.getpid() and _ours(p, sessions, pids):
            alive[p.pid] = p
    return list(alive.values())


def reap(driver_pid: int) -> int:
    """Watch ``driver_pid``; once it is gone kill what it started (see the module docstring). A
    ``SIGTERM`` (the run ended and shut Ray down) ends the watch early: then only the cluster's own
    leftovers are killed (an agent ``ray.shutdown`` left running), never the driver's other children.
    Returns how many processes were killed."""
    seen: dict[int, float] = {}
    sessions: set[str] = set()
    ended: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: ended.append(1))
    try:
        driver = psutil.Process(driver_pid)
        while not ended and driver.is_running() and driver.status() != psutil.STATUS_ZOMBIE:
            _descendants(driver, seen, sessions)
            time.sleep(POLL_S)
    except psutil.Error:
        pass
    victims = _victims(seen, sessions)
    if ended:
        pids = {str(pid) for pid in seen}
        victims = [p for p in victims if _ours(p, sessions, pids)]
    for p in victims:
        try:
            p.kill()
        except psutil.Error:
            continue
    psutil.wait_procs(victims, timeout=5)
    return len(victims)


if __name__ == "__main__":
    reap(int(sys.argv[1]))
