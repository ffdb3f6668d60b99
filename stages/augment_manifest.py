"""What a finished augment publishes besides its shards: rows by split and kind in the manifest, the
dataset card and the run's summary."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import (
    MANIFEST,
    Corpus,
)
from solnav.pipeline.datacard import languages, schema_section, sources_section, usage_section
from solnav.pipeline.portable import portable_name
from solnav.pipeline.shards import (
    CARD_LICENSE,
    dataset_card,
    shard_schemas,
    size_category,
)
from solnav.pipeline.spec import spec_markdown
from solnav.stages.sources import get_source, source_names

if TYPE_CHECKING:
    from solnav.stages.augment import AugmentConfig, InputShard


def manifest_rows(
    cfg: AugmentConfig,
    units: Sequence[InputShard],
    records: Sequence[dict[str, Any]],
    in_manifest: dict[str, Any] | None,
) -> dict[str, Any]:
    """What augment's manifest adds to the core: the input it read, rows by split and kind, skips."""
    rows: dict[str, Counter] = {}
    skipped: list[dict[str, str]] = []
    for s, rec in zip(units, records, strict=True):
        if s.kind == "samples":
            rows.setdefault(s.split, Counter()).update(rec["rows"])
            skipped += rec["skipped"]
    totals: Counter = Counter()
    for c in rows.values():
        totals.update(c)
    rule = "noise_copies x (originals + paraphrased)" if cfg.noise_variants else "noise_copies x originals"
    return {
        "input": {
            "dir": portable_name(cfg.input, Path(cfg.out)),  # relative to this output dir
            "stage": (in_manifest or {}).get("stage"),
            "config_hash": (in_manifest or {}).get("config_hash"),
        },
        "rows": {split: dict(c) for split, c in sorted(rows.items())},
        "counts": {**dict(totals), "skipped": len(skipped), "skipped_by_reason": _reasons(skipped)},
        "row_formula": f"total = originals + paraphrased + noisy; noisy = {rule}",
        "noise": {"copies": cfg.noise_copies, "variants": cfg.noise_variants, **to_dict(cfg.noise)},
        "skipped": skipped,
    }


def _reasons(skipped: list[dict[str, str]]) -> dict[str, int]:
    return dict(sorted(Counter(s["reason"] for s in skipped).items()))


def augment_card(
    manifest: dict[str, Any], *, out: Path, sample_splits: list[str], frame_splits: list[str], corpus: Corpus
) -> str:
    """The augmented corpus's card: the input's metadata and sources, what augment added, loading."""
    c, p = manifest["counts"], manifest["paraphrase"]
    schemas = shard_schemas(out, manifest["shards"])
    dataset = str(((corpus.manifest or {}).get("config") or {}).get("dataset") or "")
    spec = "The input recorded no observation spec."
    if corpus.spec is not None:
        spec = spec_markdown(corpus.spec)
    body = f"""
SOL-Nav structured observation language corpus augmented by `solnav-pipeline` {manifest["package_version"]}
(`pipeline run augment`, config hash `{manifest["config_hash"][:16]}`) from the corpus
`{manifest["input"]["dir"]}` (config hash `{(manifest["input"]["config_hash"] or "?")[:16]}`).

- `samples`: the input's rows plus paraphrased rows (`instruction_source` names the model) and noisy
  copies (`noise` holds the noise config as JSON, `noise_seed` its seed; `source_sample_id` links every
  row to the sample it was derived from).
- `frames`: the input's frames, unchanged.

Rows: {c.get("originals", 0)} originals, {c.get("paraphrased", 0)} paraphrased, {c.get("noisy", 0)} noisy,
{c.get("total", 0)} in all ({manifest["row_formula"]}). Paraphrase backend `{p["backend"]}`:
{p.get("accepted", 0)} variants kept, {p.get("rejected_total", 0)} rejected,
{p.get("instructions_failed", 0)} instructions failed (kept as original).

## Observation spec

{spec}

{sources_section(*_citation(dataset))}

{usage_section(list(schemas), sample_splits[0])}

{schema_section(schemas)}
"""
    meta = {
        **CARD_LICENSE,
        "task_categories": ["robotics", "text-classification"],
        "language": languages(out),
        "size_categories": [size_category(int(c.get("total", 0)))],
        "pretty_name": f"SOL-Nav augmented {dataset.upper() + '-CE ' if dataset else ''}corpus",
        "tags": ["vision-and-language-navigation", "matterport3d", "solnav", "data-augmentation"],
    }
    return dataset_card(
        f"SOL-Nav augmented corpus ({', '.join(sample_splits)})",
        {"samples": sample_splits, **({"frames": frame_splits} if frame_splits else {})},
        body,
        manifest["shards"],
        meta,
        schemas,
    )


def _citation(dataset: str) -> tuple[str, str]:
    """The card's source line for the input's format (another tool's corpus: its own name)."""
    return get_source(dataset).citation if dataset in source_names() else (dataset, "")


def augment_summary(
    out: Path, manifest: dict[str, Any], written: int, reused: int, status: str
) -> dict[str, Any]:
    c, p = manifest["counts"], manifest["paraphrase"]
    return {
        "out": str(out),
        "status": status,
        "rows": manifest["rows"],
        "originals": c.get("originals", 0),
        "paraphrased": c.get("paraphrased", 0),
        "noisy": c.get("noisy", 0),
        "total": c.get("total", 0),
        "skipped": c["skipped"],
        "paraphrase": {
            k: p.get(k)
            for k in (
                "backend",
                "model",
                "instructions",
                "instructions_paraphrased",
                "instructions_failed",
                "calls",
                "cache_hits",
                "accepted",
                "rejected",
                "errors",
            )
        },
        "shards_written": written,
        "shards_reused": reused,
        "manifest": str(out / MANIFEST),
    }
