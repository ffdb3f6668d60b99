"""``pipeline push``: publish a corpus (a Hub dataset repo) or a checkpoint (a model repo).

What is sent is one rule, :data:`IGNORE`, given both to :func:`publish_selection` (what ``--dry-run``
lists) and to ``huggingface_hub.upload_folder`` as ``ignore_patterns``, so the list and the upload cannot
disagree. Not sent: ``_state/`` (completion records, local input paths), ``_logs/``, the out-dir lock and
temporaries (hidden files), caches and the Trainer's intermediate ``checkpoints/``.
"""

from __future__ import annotations

import fnmatch
import re
from pathlib import Path
from typing import Any

from solnav.pipeline.corpus import MANIFEST
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import file_sha256
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.shards import shard_files

IGNORE = ["_*", ".*", "*/.*", "checkpoints/*", "*__pycache__*", "*.pyc"]
"""``fnmatch`` patterns on paths relative to the output dir (``*`` crosses ``/``, as in
``huggingface_hub``): top-level ``_state/`` and ``_logs/``, any hidden file or folder (``.lock``,
``.cache/``, ``.x.parquet.tmp-123``), the intermediate checkpoints, Python caches."""


def repo_type(out: Path) -> str:
    """``dataset`` for a finished convert / augment output, ``model`` for a finished train output."""
    out = Path(out)
    if not out.is_dir():
        raise PipelineError(f"{out}: not a directory")
    if (out / "train_config.json").is_file():
        if not (out / "adapter_config.json").is_file():
            raise PipelineError(f"{out}: training did not finish (no adapter_config.json); nothing to push")
        return "model"
    manifest = out / MANIFEST
    if not manifest.is_file():
        raise PipelineError(
            f"{out}: no manifest.json or train_config.json (not a finished corpus or checkpoint)"
        )
    doc = read_json(manifest)
    stage = doc.get("stage") if isinstance(doc, dict) else None
    if stage not in ("convert", "augment"):
        raise PipelineError(f"{out}: a {stage} output; push publishes corpora and checkpoints")
    return "dataset"


def check_repo_id(repo_id: str) -> None:
    """A Hub repo id (``user/name``), checked by ``huggingface_hub``'s own rule where it is installed."""
    try:
        from huggingface_hub.utils import HFValidationError, validate_repo_id
    except ImportError:  # --dry-run works without the hub extra: the same rule, roughly
        if not re.fullmatch(r"[\w][\w.-]{0,95}(/[\w][\w.-]{0,95})?", repo_id) or ".." in repo_id:
            raise PipelineError(f"REPO_ID: {repo_id!r} is not a valid Hub repo id (user/name)") from None
        return
    try:
        validate_repo_id(repo_id)
    except HFValidationError as exc:
        raise PipelineError(f"REPO_ID: {repo_id!r} is not a valid Hub repo id ({exc})") from None


def verify(out: Path, kind: str) -> None:
    """What a push sends is what the output says it is: every shard ``manifest.json`` lists is there
    with its size and sha256, no shard is there that it does not list; a checkpoint has its adapter."""
    out = Path(out)
    if kind == "model":
        for name in ("adapter_model.safetensors", "adapter_config.json"):
            if not (out / name).is_file():
                raise PipelineError(f"{out / name}: missing; the checkpoint is incomplete")
        read_json(out / "adapter_config.json")
        return
    shards = read_json(out / MANIFEST).get("shards")
    if not isinstance(shards, list) or not all(isinstance(s, dict) and "path" in s for s in shards):
        raise PipelineError(f"{out / 'manifest.json'}: field 'shards': expected a list of shard records")
    for s in shards:
        path = out / str(s["path"])
        if not path.is_file():
            raise PipelineError(f"{path}: missing; manifest.json lists it ({s['path']})")
        if path.stat().st_size != s.get("bytes") or file_sha256(path) != s.get("sha256"):
            raise PipelineError(
                f"{path}: differs from manifest.json (size or sha256); the corpus changed after it was "
                "written: convert or augment it again"
            )
    listed = {str(s["path"]) for s in shards}
    extra = [f"{k}/{p.name}" for k in ("samples", "frames") for p in shard_files(out, k)]
    extra = [e for e in extra if e not in listed]
    if extra:
        raise PipelineError(f"{out / extra[0]}: a shard manifest.json does not list; remove it or rerun")


def _ignored(rel: str) -> bool:
    return any(fnmatch.fnmatchcase(rel, pat) for pat in IGNORE)


def publish_selection(out: Path) -> list[tuple[str, int]]:
    """``(path relative to out, bytes)`` of every file a push sends, sorted."""
    out = Path(out)
    files = (p for p in out.rglob("*") if p.is_file() and not p.is_symlink())
    chosen = ((p.relative_to(out).as_posix(), p) for p in files)
    return sorted((rel, p.stat().st_size) for rel, p in chosen if not _ignored(rel))


def push(out: Path, repo_id: str, *, private: bool, revision: str | None, dry_run: bool) -> dict[str, Any]:
    """List (``dry_run``) or upload what :func:`publish_selection` selects; returns the summary."""
    check_repo_id(repo_id)
    kind = repo_type(out)
    verify(out, kind)
    files = publish_selection(out)
    summary: dict[str, Any] = {
        "repo_id": repo_id,
        "repo_type": kind,
        "revision": revision or "main",
        "private": private,
        "files": [{"path": rel, "bytes": size} for rel, size in files],
        "total_files": len(files),
        "total_bytes": sum(size for _, size in files),
        "dry_run": dry_run,
    }
    if dry_run:
        return summary
    try:
        from huggingface_hub import HfApi
    except ImportError:
        raise PipelineError(
            "pipeline push needs huggingface_hub: pip install 'solnav-pipeline[hub]'"
        ) from None

    # The documented calls: a repo of the right type (kept if it exists), a branch for --revision, then
    # one commit of the folder with the same ignore rule the dry run applied.
    api = HfApi()
    api.create_repo(repo_id, repo_type=kind, private=private, exist_ok=True)
    if revision:
        api.create_branch(repo_id, branch=revision, repo_type=kind, exist_ok=True)
    commit = api.upload_folder(
        folder_path=str(out),
        repo_id=repo_id,
        repo_type=kind,
        revision=revision,
        ignore_patterns=IGNORE,
        commit_message=f"pipeline push: {len(files)} files",
    )
    summary["commit_url"] = str(getattr(commit, "commit_url", commit))
    return summary
