"""What a finished conversion publishes besides its shards: the manifest's accounting of every input
episode, the dataset card and the run's summary."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from solnav.pipeline.corpus import (
    MANIFEST,
)
from solnav.pipeline.datacard import languages, schema_section, sources_section, usage_section
from solnav.pipeline.episodes import Episode, Skipped
from solnav.pipeline.shards import (
    CARD_LICENSE,
    dataset_card,
    shard_schemas,
    size_category,
)
from solnav.pipeline.spec import ObservationSpec, spec_markdown
from solnav.stages.convert_plan import natural_key
from solnav.stages.sources import get_source

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig


def skip_entry(ep: Episode | Skipped, reason: str, detail: str) -> dict[str, Any]:
    return {
        "split": ep.split,
        "episode_id": ep.episode_id,
        "status": "skipped",
        "reason": reason,
        "detail": detail,
    }


def manifest_accounting(
    cfg: ConvertConfig, records: Sequence[dict[str, Any]], skipped: list[Skipped], notes: dict[str, str]
) -> dict[str, Any]:
    """What convert's manifest adds to the core: every input episode's outcome, counts, drift."""
    accounting: list[dict[str, Any]] = [skip_entry(s, s.reason, s.detail) for s in skipped]
    frames = samples = 0
    for rec in records:
        frames += rec["frames"]
        samples += rec["samples"]
        accounting += rec["episodes"]
    for a in accounting:
        if a["episode_id"] in notes:
            a["note"] = notes[a["episode_id"]]
    accounting.sort(key=lambda a: (cfg.splits.index(a["split"]), natural_key(a["episode_id"])))
    converted = sum(a["status"] == "converted" for a in accounting)
    per_split = {s: Counter(a["status"] for a in accounting if a["split"] == s) for s in cfg.splits}
    reasons = Counter(a["reason"] for a in accounting if a["status"] == "skipped")
    drifts = [a["drift"]["final_m"] for a in accounting if a.get("drift")]
    modes = Counter(a["replay"] for a in accounting if a.get("replay"))
    return {
        "counts": {
            "episodes": len(accounting),
            "converted": converted,
            "skipped": len(accounting) - converted,
            "skipped_by_reason": dict(sorted(reasons.items())),
            "trajectories": len({a["frames_key"] for a in accounting if a["status"] == "converted"}),
            "frames": frames,
            "samples": samples,
            "splits": {
                s: {"episodes": sum(c.values()), "converted": c["converted"]} for s, c in per_split.items()
            },
        },
        "empty_splits": [s for s, c in per_split.items() if not c["converted"]],
        "drift": {
            "episodes": len(drifts),
            "final_m_mean": round(float(np.mean(drifts)), 4) if drifts else None,
            "final_m_max": round(float(np.max(drifts)), 4) if drifts else None,
            "replay": dict(sorted(modes.items())),
        },
        "episodes": accounting,
    }


def corpus_card(cfg: ConvertConfig, out: Path, splits: list[str], manifest: dict[str, Any]) -> str:
    """The dataset card: Hub metadata, what the corpus is, its spec, how it was made, sources, loading."""
    counts = manifest["counts"]
    schemas = shard_schemas(out, manifest["shards"])
    style = f"`{cfg.prompt.style}`" + ("" if cfg.write_prompt else ", not stored: render it from frames")
    fmt = get_source(cfg.dataset)
    source, how = fmt.title, fmt.how
    body = f"""
Structured observation language (SOL-Nav) for vision-and-language navigation: {source}
{how}, each step's depth, semantic class and colour written as text grids,
paired with the instruction and the next four actions.

- `samples`: one row per (instruction, step): instruction, the next four SOL-Nav actions (0 stop,
  1 turn_left, 2 turn_right, 3 move_forward; padded with stop), the frame steps the prompt shows and the
  prompt text (style {style}).
- `frames`: one row per rendered step: pose, action, and the depth / semantic / colour grids at
  resolutions {", ".join(f"{r}x{r}" for r in cfg.resolutions)} (row-major; depth in metres,
  0 = no valid pixel).

Splits {", ".join(splits)}; {counts["converted"]} episodes converted, {counts["skipped"]} skipped (reasons
in `manifest.json`), {counts["frames"]} frames, {counts["samples"]} samples.

## How it was made

`pipeline run convert` of `solnav-pipeline` {manifest["package_version"]} (config hash
`{manifest["config_hash"][:16]}`, schema version {manifest["schema_version"]}): each trajectory replayed
once with the {cfg.sim.backend} backend ({cfg.sim.render} rendering), actions `{cfg.actions}`. The resolved
config, every input file (by dataset, split and kind, with its sha256) and every episode's outcome are in
`manifest.json`.

## Observation spec

What determines a frame and its prompt (`manifest.json` key `observation_spec`, version
{manifest["observation_spec"]["version"]}): readers, training and evaluation refuse a corpus or a setting
that differs from it.

{card_reference(manifest, fmt.citation, schemas, splits[0])}
"""
    meta = card_meta(
        out,
        counts["samples"],
        f"SOL-Nav {source} corpus",
        ["vision-and-language-navigation", fmt.tag, "matterport3d", "solnav"],
    )
    title = f"SOL-Nav corpus: {cfg.dataset} ({', '.join(splits)})"
    return dataset_card(title, _card_configs(splits), body, manifest["shards"], meta, schemas)


def card_reference(
    manifest: dict[str, Any], citation: tuple[str, str], schemas: dict[str, Any], split: str
) -> str:
    """The card sections every corpus ends with: its spec, sources and terms, how to load it, schemas."""
    spec = spec_markdown(ObservationSpec.from_dict(manifest["observation_spec"]))
    return "\n\n".join(
        [spec, sources_section(*citation), usage_section(list(schemas), split), schema_section(schemas)]
    )


def card_meta(out: Path, samples: int, pretty: str, tags: list[str]) -> dict[str, Any]:
    """The card's Hub metadata of a corpus."""
    return {
        **CARD_LICENSE,
        "task_categories": ["robotics", "text-classification"],
        "language": languages(out),
        "size_categories": [size_category(samples)],
        "pretty_name": pretty,
        "tags": tags,
    }


def _card_configs(splits: list[str]) -> dict[str, list[str]]:
    return {"samples": splits, "frames": splits}


def convert_summary(
    out: Path, manifest: dict[str, Any], *, written: int, reused: int, status: str, timing: dict
) -> dict[str, Any]:
    counts = manifest["counts"]
    frame_bytes = sum(s["bytes"] for s in manifest["shards"] if s["path"].startswith("frames/"))
    sample_bytes = sum(s["bytes"] for s in manifest["shards"] if s["path"].startswith("samples/"))
    n = max(counts["samples"], 1)
    return {
        "out": str(out),
        "status": status,
        "episodes": counts["episodes"],
        "converted": counts["converted"],
        "skipped": counts["skipped"],
        "skipped_by_reason": counts["skipped_by_reason"],
        "empty_splits": manifest.get("empty_splits", []),
        "trajectories": counts["trajectories"],
        "frames": counts["frames"],
        "samples": counts["samples"],
        "shards_written": written,
        "shards_reused": reused,
        "bytes_frames": frame_bytes,
        "bytes_samples": sample_bytes,
        "bytes_per_sample": round((frame_bytes + sample_bytes) / n, 1),
        "drift_final_m_mean": manifest["drift"]["final_m_mean"],
        "timing": timing,
        "config_hash": manifest["config_hash"],
        "manifest": str(out / MANIFEST),
    }
