"""Logs: stdlib ``logging`` under the ``solnav`` logger, so a user's own handlers and levels apply.

The CLI sets the level of its stderr handler (``-q`` warnings, default info, ``-v`` debug); a library user
who configures nothing sees warnings only (Python's last-resort handler). Every stage run also appends its
records to ``OUT/_logs/<stage>.log`` (with times), which ``pipeline push`` never sends.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOGGER = "solnav"
LOG_DIR = "_logs"
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger(LOGGER)
log.setLevel(logging.DEBUG)  # handlers choose what they show


class _Stderr(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when a record is emitted (test runners swap it)."""

    @property  # type: ignore[override]
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, value: object) -> None:
        pass


def configure(verbosity: int) -> None:
    """One stderr handler on the ``solnav`` logger: -1 warnings, 0 info, 1 (and more) debug."""
    for h in [h for h in log.handlers if getattr(h, "_solnav_cli", False)]:
        log.removeHandler(h)
    handler = _Stderr()
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    handler.setLevel(logging.WARNING if verbosity < 0 else logging.INFO if verbosity == 0 else logging.DEBUG)
    handler._solnav_cli = True  # type: ignore[attr-defined]
    log.addHandler(handler)


class _LogFile(logging.FileHandler):
    """The run's log file. A record it cannot write (a full disk) is dropped: logging's default prints a
    traceback to stderr, and the write that failed the job reports the disk error itself, on one line."""

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        pass


@contextmanager
def stage_log(out: Path, stage: str) -> Iterator[logging.Logger]:
    """Append the block's records to ``out/_logs/<stage>.log``; yields the stage's logger."""
    path = Path(out) / LOG_DIR / f"{stage}.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = _LogFile(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter(_FORMAT))
    handler.setLevel(logging.DEBUG)
    log.addHandler(handler)
    try:
        yield logging.getLogger(f"{LOGGER}.{stage}")
    except BaseException as exc:  # into the file only: the CLI reports the error itself, on one line
        handler.handle(
            log.makeRecord(log.name, logging.ERROR, __file__, 0, "%s failed: %s", (stage, exc), None)
        )
        raise
    finally:
        log.removeHandler(handler)
        handler.close()
