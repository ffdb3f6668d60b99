"""The one error type the public API raises for bad input.

Every public function that rejects its input raises :class:`PipelineError` (a ``ValueError``) with a
message that names the problem: the file, the record and the field where there is one. The CLI turns it
into a one-line message and exit code 2 instead of a traceback.
"""

from __future__ import annotations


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
