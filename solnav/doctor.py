"""``pipeline doctor``: what this install can do, so a user sees a missing backend before a job fails."""

from __future__ import annotations

import importlib
import os
import platform
import sys
import tempfile
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from solnav.pipeline import __version__
from solnav.pipeline.sim.base import BACKENDS

PACKAGES = (
    "numpy", "numba", "pyarrow", "trimesh", "embreex", "plyfile", "ray", "datasets", "duckdb", "polars",
    "torch", "transformers", "peft", "accelerate", "httpx", "habitat-sim",
)  # fmt: skip


def _version(dist: str) -> str | None:
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _backend(module: str) -> str:
    """'ok' if the backend's module imports, else the import error (habitat-sim's is the common one)."""
    try:
        importlib.import_module(module)
    except Exception as exc:  # any import failure is a finding to report, not a crash
        return f"unavailable: {type(exc).__name__}: {exc}"
    return "ok"


def backend_status() -> dict[str, str]:
    """Every registered simulator backend: whether the library it needs imports."""
    return {name: _backend(b.requires) for name, b in BACKENDS.items()}


def _devices() -> dict[str, Any]:
    info: dict[str, Any] = {"cpu_count": os.cpu_count()}
    try:
        import torch
    except ImportError:
        info["torch"] = "not installed (pip install 'solnav-pipeline[train]')"
        return info
    info["cuda"] = torch.cuda.is_available()
    if torch.cuda.is_available():
        info["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        info["bf16"] = torch.cuda.is_bf16_supported()
    return info


def _habitat() -> dict[str, Any]:
    """habitat-sim's version, renderer and a tiny render (a child process, 10-20 s), if it imports."""
    status = _backend("habitat_sim")
    if status != "ok":
        return {"status": status}
    from solnav.pipeline.demo.generate import generate
    from solnav.pipeline.sim.habitat import probe

    with tempfile.TemporaryDirectory(prefix="solnav-probe-") as tmp:
        generate(Path(tmp), scenes=1, episodes_per_scene=1, seed=0, fmt="r2r", progress=False)
        return {"status": "ok", **probe(next(Path(tmp).rglob("*.glb")))}


def report() -> dict[str, Any]:
    """A JSON-able inventory: Python, package versions, simulator backends (habitat-sim: also whether it
    renders), devices."""
    return {
        "solnav-pipeline": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": {p: _version(p) or "missing" for p in PACKAGES},
        "backends": backend_status(),
        "habitat_sim": _habitat(),
        "devices": _devices(),
    }
