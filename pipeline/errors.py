"""The one error type the public API raises for bad input.

Every public function that rejects its input raises :class:`PipelineError` (a ``ValueError``) with a
message that names the problem: the file, the record and the field where there is one. The CLI turns it
into a one-line message and exit code 2 instead of a traceback.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


class PipelineError(ValueError):
    """Bad input: a wrong shape, an unknown id, a malformed file, an invalid config key."""


def where(file: object | None = None, record: object | None = None, field: str | None = None) -> str:
    """Format a location prefix such as ``train.json.gz: episode 12: field 'goals'``."""
    parts = []
    if file is not None:
        parts.append(str(file))
    if record is not None:
        parts.append(f"episode {record}")
    if field is not None:
        parts.append(f"field {field!r}")
    return ": ".join(parts)


class SetupError(PipelineError):
    """The environment or the configuration is at fault, not one episode: a model, backend or library
    that cannot load, a bad setting. It stops the job (exit 2) before anything is claimed and is never
    recorded as a per-episode skip."""


@contextmanager
def naming(path: object, action: str = "write") -> Iterator[None]:
    """Re-raise an I/O error that does not say which file it is about (``OSError: [Errno 28] Error
    writing bytes to file``, pyarrow's ``Parquet magic bytes not found``) as a :class:`PipelineError`
    naming ``path``; an ``OSError`` that names its own file passes unchanged."""
    try:
        yield
    except PipelineError:
        raise
    except OSError as exc:
        if exc.filename:
            raise
        raise PipelineError(f"{path}: cannot {action} ({exc.strerror or exc})") from None
    except Exception as exc:
        if type(exc).__module__.split(".", 1)[0] != "pyarrow":
            raise
        raise PipelineError(f"{path}: cannot {action} ({type(exc).__name__}: {exc})") from None
