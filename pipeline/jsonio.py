"""JSON read in one way everywhere: a problem names the file, and nesting is bounded.

Python's JSON decoder recurses once per nesting level, so a hostile file of ``[[[[...]]]]`` ends in a
``RecursionError`` (a traceback) inside the decoder, or, just below the interpreter's limit, in any
recursive code that walks the document later. Every JSON document the pipeline reads (episodes, gt,
manifests, completion records, checkpoints' configs, LeRobot metadata) goes through :func:`loads`, which
refuses one nested deeper than :data:`MAX_DEPTH` levels, naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from solnav.pipeline.errors import PipelineError

MAX_DEPTH = 64
"""The deepest nesting of objects and arrays accepted. R2R-CE / RxR-CE episodes nest 5 levels deep,
LeRobot metadata and the pipeline's own files fewer than 10."""


def depth(doc: Any) -> int:
    """How deeply objects and arrays nest in a parsed document (a scalar: 0), without recursion."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, level = stack.pop()
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else None
        if children is None:
            continue
        deepest = max(deepest, level)
        if level > MAX_DEPTH:
            break
        stack.extend((c, level + 1) for c in children)
    return deepest


def loads(text: str | bytes, where: object) -> Any:
    """Parse JSON text read from ``where`` (a file, or a file and record), naming it on any problem."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PipelineError(
            f"{where}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    except UnicodeDecodeError as exc:
        raise PipelineError(f"{where}: not UTF-8 text ({exc})") from None
    except RecursionError:
        raise PipelineError(f"{where}: JSON nested deeper than {MAX_DEPTH} levels") from None
    if depth(doc) > MAX_DEPTH:
        raise PipelineError(f"{where}: JSON nested deeper than {MAX_DEPTH} levels")
    return doc


def read_json(path: str | Path, what: str = "file") -> Any:
    """Read and parse a JSON file, naming it when it is missing, unreadable, malformed or too deep."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise PipelineError(f"{p}: {what} not found") from None
    except IsADirectoryError:
        raise PipelineError(f"{p}: {what} is a directory, expected a JSON file") from None
    return loads(data, p)
