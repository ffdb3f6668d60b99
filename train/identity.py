"""What a training run is, for the one claim rule of every stage: its config without ``out`` and every
file it reads, by content (the corpora's manifests and shards, a local base model's files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import MANIFEST
from solnav.pipeline.hashing import digest_of, fingerprints, local_files
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.portable import portable_name
from solnav.pipeline.shards import shard_files
from solnav.pipeline.stage import check_claim, identity_hash
from solnav.train.config import CONFIG_FILE, TrainConfig


def finished_run(cfg: TrainConfig, chash: str) -> dict[str, Any] | None:
    """A finished run's summary, else None (train, resuming from the last checkpoint). The claim is
    ``train_config.json`` under the one claim rule of every stage (``pipeline.stage.check_claim``):
    an out dir bound to another config or other data is refused once it holds results (a checkpoint,
    metrics); a claim without any (a run that stopped before its first checkpoint) is trained again."""
    out = Path(cfg.out)
    started = (out / "metrics.json").is_file() or any((out / "checkpoints").glob("checkpoint-*"))
    inputs = train_inputs(cfg)
    rerun = check_claim(out, "train", chash, digest_of(inputs), inputs, results=started, claim=CONFIG_FILE)
    if not rerun or not (out / "metrics.json").is_file():
        return None
    summary = read_json(out / "metrics.json").get("summary")
    if not isinstance(summary, dict):
        return None  # an unfinished or damaged record: train (resuming from the last checkpoint)
    return {**summary, "out": str(out), "skipped": "already trained with this config"}


def train_identity(cfg: TrainConfig) -> str:
    """The job identity of a training run: its config without ``out`` (the rule of every stage); the
    data and base model are identified by content beside it (:func:`train_inputs`)."""
    return identity_hash(to_dict(cfg))


def train_inputs(cfg: TrainConfig) -> dict[str, str]:
    """Every file training reads, by content, under portable names: the corpora and a local base model."""
    return {**data_fingerprints(cfg.data, Path(cfg.out)), **model_fingerprints(cfg.model, Path(cfg.out))}


def data_fingerprints(data: Sequence[Path], out: Path) -> dict[str, str]:
    """sha256 of every file training reads from each corpus, by content (cached by path, size and
    mtime): its ``manifest.json`` and every samples and frames shard, so an edited shard is never
    "already trained"; keyed ``data<i>/<file>`` (``train.data[i]``), so ``train_config.json`` names no
    local path."""
    files: list[Path] = []
    for d in map(Path, data):
        files += [d / MANIFEST] if (d / MANIFEST).is_file() else []
        files += shard_files(d, "samples") + shard_files(d, "frames")
    roots = {f"data{i}": Path(d) for i, d in enumerate(data)}
    return {portable_name(p, out, roots): h for p, h in fingerprints(files).items()}


def model_fingerprints(model: str, out: Path) -> dict[str, str]:
    """sha256 of every file of a local base model, keyed ``model/<file>``: weights changed in place are
    never "already trained"; a hub id has none (the hub's revision names it)."""
    from solnav.pipeline.policy.model import resolve_model_source

    root = Path(resolve_model_source(model))
    return {portable_name(p, out, {"model": root}): h for p, h in fingerprints(local_files(root)).items()}
