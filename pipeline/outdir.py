"""An output directory is this project's, or it is refused, before anything is written into it.

A stage publishes files under fixed names (``README.md``, ``manifest.json``, ``config.json``, ...), so a
directory the user pointed ``out`` at by mistake (the current directory, a dataset, a home folder) would
have its files replaced. A directory is ours when it is missing or empty, when it holds this stage's
claim file written by this project (``config.json`` with ``stage`` and ``config_hash``; train:
``train_config.json``), or when it holds only what a run writes before its claim (the lock, the logs,
temporaries). Anything else is refused, naming what is there; whether the claim is for this config is
:func:`solnav.pipeline.stage.claim_out_dir`'s question, asked later under the lock.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.jsonio import read_json

CLAIMS = ("config.json", "train_config.json")
"""The claim files of the outputs (the batch stages', train's), each naming its stage."""
BEFORE_CLAIM = frozenset({".lock", ".cache", "_logs", "_state"})
"""What a run writes into ``out`` before its claim file (a run killed right then leaves them)."""
SHOWN = 5
"""How many foreign entries a refusal names."""


def entries(out: Path) -> list[str]:
    """The names in ``out`` except what a run writes before its claim and hidden temporaries."""
    return sorted(
        p.name for p in Path(out).iterdir() if p.name not in BEFORE_CLAIM and not _temporary(p.name)
    )


def _temporary(name: str) -> bool:
    return name.startswith(".") and ".tmp-" in name


def read_claim(path: Path) -> dict[str, Any]:
    """A claim file this project wrote (an object with ``stage`` and ``config_hash`` strings), or a
    refusal saying that it is someone else's."""
    doc = read_json(path)
    if not (
        isinstance(doc, dict)
        and isinstance(doc.get("stage"), str)
        and isinstance(doc.get("config_hash"), str)
    ):
        raise PipelineError(
            f"{path}: not written by solnav-pipeline (no 'stage' and 'config_hash'); "
            f"use another output directory (files this project did not write are never replaced)"
        )
    return doc


def describe(names: list[str]) -> str:
    more = len(names) - SHOWN
    return ", ".join(names[:SHOWN]) + (f" and {more} more" if more > 0 else "")


def check_out_dir(out: Path, stage: str, claim: str = "config.json") -> bool:
    """Refuse ``out`` unless it is ours for ``stage`` (see the module docstring); read only. Returns
    whether it holds a claim."""
    out = Path(out)
    if not out.exists():
        return False
    if not out.is_dir():
        raise PipelineError(f"{out}: not a directory (an output directory is needed)")
    if (out / claim).is_file():
        read_claim(out / claim)
        return True
    refuse_foreign(out, entries(out), stage)
    return False


def refuse_foreign(out: Path, names: list[str], stage: str) -> None:
    """Refuse ``out`` when it holds ``names`` (entries that are not ``stage``'s): another output's claim
    file names that output, anything else is listed as files this project did not write."""
    for claim in CLAIMS:
        if claim in names:
            doc = read_claim(out / claim)
            raise PipelineError(
                f"{out}: holds {_a(doc['stage'])} output ({claim}, config hash {doc['config_hash'][:16]}), "
                f"not {_a(stage)} output; use another out dir"
            )
    if names:
        raise PipelineError(
            f"{out}: holds files this project did not write ({describe(names)}); use a new or empty "
            "output directory (they would be replaced)"
        )


def _a(stage: str) -> str:
    return f"{'an' if stage[:1] in 'aeiou' else 'a'} {stage}"
