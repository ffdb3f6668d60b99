"""What a finished DAgger collection publishes besides its shards: the manifest's provenance (round,
beta, checkpoint, settings) and every episode's outcome, the dataset card and the run's summary."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from solnav.pipeline.corpus import MANIFEST
from solnav.pipeline.shards import dataset_card, shard_schemas
from solnav.stages.convert_manifest import card_meta, card_reference
from solnav.stages.convert_plan import natural_key
from solnav.stages.sources import get_source

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig
    from solnav.stages.dagger import DaggerConfig

SETTINGS = (
    "p", "beta", "seed", "strategy", "max_steps", "turn_steps", "mid_goal_radius", "goal_radius",
    "takeover_stop_distance", "takeover_error_ratio", "takeover_max_errors", "keep_goal_radius",
    "keep_ratio", "keep_ratio_takeover",
)  # fmt: skip


def dagger_accounting(
    cfg: DaggerConfig, records: Sequence[dict[str, Any]], checkpoint_sha256: str
) -> dict[str, Any]:
    """The manifest's ``dagger`` block (provenance and totals), counts and every episode's outcome."""
    accounting = [a for rec in records for a in rec["episodes"]]
    accounting.sort(key=lambda a: (cfg.splits.index(a["split"]), natural_key(a["episode_id"])))
    kept = [a for a in accounting if a["status"] == "collected"]
    rolled = [a for a in accounting if "steps" in a]
    reasons = Counter(a["reason"] for a in accounting if a["status"] == "skipped")
    per_split = {s: Counter(a["status"] for a in accounting if a["split"] == s) for s in cfg.splits}
    policy_steps = sum(a["policy_steps"] for a in kept)
    expert_steps = sum(a["expert_steps"] for a in kept)
    return {
        "dagger": {
            "round": cfg.round,
            "beta": cfg.beta_value,
            "checkpoint": str(cfg.checkpoint),
            "checkpoint_sha256": checkpoint_sha256,
            "settings": {k: getattr(cfg, k) for k in SETTINGS},
            "rolled_out": len(rolled),
            "kept": len(kept),
            "reached_goal": sum(bool(a.get("reached_goal")) for a in rolled),
            "takeovers": sum(a["takeovers"] for a in rolled),
            "kept_policy_steps": policy_steps,
            "kept_expert_steps": expert_steps,
            "kept_policy_share": round(policy_steps / max(1, policy_steps + expert_steps), 4),
        },
        "counts": {
            "episodes": len(accounting),
            "collected": len(kept),
            "skipped": len(accounting) - len(kept),
            "skipped_by_reason": dict(sorted(reasons.items())),
            "frames": sum(r["frames"] for r in records),
            "samples": sum(r["samples"] for r in records),
            "splits": {
                s: {"episodes": sum(c.values()), "collected": c["collected"]} for s, c in per_split.items()
            },
        },
        "episodes": accounting,
    }


def dagger_card(cfg: DaggerConfig, ccfg: ConvertConfig, out: Path, manifest: dict[str, Any]) -> str:
    """The dataset card: what the corpus is, how it was collected, its spec, sources, loading, schema."""
    counts, d = manifest["counts"], manifest["dagger"]
    splits = [s for s in cfg.splits if counts["splits"][s]["collected"]] or list(cfg.splits)
    schemas = shard_schemas(out, manifest["shards"])
    fmt = get_source(ccfg.dataset)
    body = f"""
Structured observation language (SOL-Nav) for vision-and-language navigation, collected with DAgger on
{fmt.title}: a trained policy rolled out in the simulator, mixed with the expert (the greedy geodesic
follower aimed at the reference path's next waypoint), every visited state written as depth, semantic and
colour grids with the instruction and, as its label, the expert's next four actions from that state.

- `samples`: one row per step of a kept rollout: instruction, the expert's next four SOL-Nav actions
  (0 stop, 1 turn_left, 2 turn_right, 3 move_forward; padded with stop), the frame steps the prompt shows,
  the prompt text (style `{ccfg.prompt.style}`), and provenance: `dagger_round`, `beta`, `actor` (who
  chose the action executed at that step: `policy` or `expert`), `expert_waypoint`, `checkpoint_sha256`.
- `frames`: one row per visited step: pose, the action executed there, and the grids at resolutions
  {", ".join(f"{r}x{r}" for r in ccfg.resolutions)}.

Round {d["round"]}, beta {d["beta"]:.4g}: {d["rolled_out"]} episodes rolled out, {d["kept"]} kept by the
keep-filter ({counts["frames"]} frames, {counts["samples"]} samples; the policy chose
{100 * d["kept_policy_share"]:.1f}% of the kept steps' actions, the expert took over {d["takeovers"]} times).

## How it was made

`pipeline run dagger` of `solnav-pipeline` {manifest["package_version"]} (config hash
`{manifest["config_hash"][:16]}`, schema version {manifest["schema_version"]}) with the checkpoint of
sha256 `{d["checkpoint_sha256"][:16]}` and the {ccfg.sim.backend} backend. The settings, every input
file with its sha256 and every episode's outcome are in `manifest.json`.

## Observation spec

The source corpus's, unchanged: this corpus trains beside it.

{card_reference(manifest, fmt.citation, schemas, splits[0])}
"""
    tags = ["vision-and-language-navigation", fmt.tag, "matterport3d", "solnav", "dagger"]
    meta = card_meta(out, counts["samples"], f"SOL-Nav {fmt.title} DAgger round {d['round']}", tags)
    title = f"SOL-Nav DAgger corpus: {ccfg.dataset} round {d['round']} ({', '.join(splits)})"
    return dataset_card(title, {"samples": splits, "frames": splits}, body, manifest["shards"], meta, schemas)


def dagger_summary(
    out: Path, manifest: dict[str, Any], *, written: int, reused: int, status: str
) -> dict[str, Any]:
    counts, d = manifest["counts"], manifest["dagger"]
    return {
        "out": str(out),
        "status": status,
        "round": d["round"],
        "beta": d["beta"],
        "episodes": counts["episodes"],
        "collected": counts["collected"],
        "skipped_by_reason": counts["skipped_by_reason"],
        "reached_goal": d["reached_goal"],
        "takeovers": d["takeovers"],
        "kept_policy_share": d["kept_policy_share"],
        "frames": counts["frames"],
        "samples": counts["samples"],
        "shards_written": written,
        "shards_reused": reused,
        "config_hash": manifest["config_hash"],
        "manifest": str(out / MANIFEST),
    }
