"""One policy on one split as a batch stage (:class:`PolicyEval`): which episodes, what binds the
output directory (config and input content), resume from the records, and the policy's summary."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence, Set
from pathlib import Path
from typing import Any

import numpy as np

from solnav.eval.agents import CheckpointAgent, policy_dir
from solnav.eval.behaviour import behaviour
from solnav.eval.config import SELECTION_KEYS, EvalConfig, donor_corpus
from solnav.eval.metrics import summarize
from solnav.eval.observing import Observing
from solnav.eval.outputs import finite, write_outputs
from solnav.eval.worker import Job, Task, cached, close_cache, evaluate_episode, record_name
from solnav.pipeline.config import to_dict
from solnav.pipeline.episodes import Episode, episode_files, read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import digest_of, fingerprints, local_files
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.policy.checkpoint import checkpoint_files
from solnav.pipeline.shards import shard_files
from solnav.pipeline.sim.scene_io import scene_inputs
from solnav.pipeline.stage import BatchStage, identity_hash


def selection_holdout(cfg: EvalConfig) -> tuple[set[str], list[str]]:
    """``(episode ids to leave out, warnings)``: the checkpoint was selected on episodes of this split,
    so closed-loop numbers on them would be optimistic (the same rule as train's reported metrics)."""
    path = None if cfg.checkpoint is None else cfg.checkpoint / "metrics.json"
    if path is None or not path.is_file():
        return set(), []
    doc = read_json(path)
    selection = (doc.get("selection") if isinstance(doc, dict) else None) or {}
    if not isinstance(selection, dict):
        raise PipelineError(f"{path}: field 'selection': expected an object")
    if selection.get("split") != cfg.split:
        return set(), []
    held = set(selection.get("held_out_episodes") or [])
    if held and cfg.selection_episodes == "exclude":
        return held, []
    what = f"{len(held)} held-out episodes of" if held else "all of"
    return set(), [
        f"the checkpoint was selected on {what} split {cfg.split!r} (train.selection), which this eval "
        "reports: its numbers are optimistic"
    ]


def _load_episodes(
    cfg: EvalConfig, policy: str, exclude: Set[str] = frozenset()
) -> tuple[list[Episode], list[dict[str, Any]], bool]:
    """The split's episodes for ``policy`` (after selection), read skips, and whether gt exists."""
    roles = cfg.roles if cfg.dataset == "rxr" else ()
    files = episode_files(cfg.dataset, cfg.episodes, cfg.split, roles or ("guide",))
    has_gt = all(gt.is_file() for _, _, gt in files)
    if policy == "oracle" and not has_gt:
        missing = next(gt for _, _, gt in files if not gt.is_file())
        raise PipelineError(f"eval.policies: 'oracle' replays gt actions, but {missing} does not exist")
    split = read_split(
        cfg.dataset,
        cfg.episodes,
        cfg.split,
        cfg.scenes,
        roles=roles or ("guide",),
        languages=cfg.languages or None,
        need_actions=policy == "oracle",
        require_gt=False,
    )
    eps = [e for e in split.episodes if e.episode_id not in exclude]
    if cfg.episode_ids:
        wanted = set(cfg.episode_ids)
        eps = [e for e in eps if e.episode_id in wanted]
    if cfg.limit:
        eps = eps[: cfg.limit]
    skipped = [dataclasses.asdict(s) for s in split.skipped]
    if cfg.episode_ids:
        skipped = [s for s in skipped if s["episode_id"] in set(cfg.episode_ids)]
    return eps, skipped, has_gt


def _job_config(cfg: EvalConfig, policy: str, prompt: PromptConfig, obs: Observing) -> dict[str, Any]:
    """What one policy's results depend on (binds its output directory)."""
    d = to_dict(cfg)
    for k in SELECTION_KEYS:
        d.pop(k, None)
    d.update(
        policy=policy,
        prompt=to_dict(prompt),
        sim=to_dict(obs.sim),
        resolutions=list(obs.resolutions),
        color_table=obs.color_rules,
    )
    if policy.startswith("checkpoint"):
        d["checkpoint"] = str(cfg.checkpoint)
    if policy == "checkpoint:grids_swapped":
        d["donors"] = str(donor_corpus(cfg))
    return d


def _load_records(out: Path, eps: list[Episode]) -> dict[str, dict[str, Any]]:
    found = {}
    for ep in eps:
        p = out / "episodes" / record_name(ep.episode_id)
        if p.is_file():
            try:
                rec = read_json(p)
            except PipelineError:
                continue  # never completed (records are written atomically, but be safe): redo it
            if isinstance(rec, dict) and rec.get("episode_id") == ep.episode_id:
                found[ep.episode_id] = rec
    return found


def _input_files(cfg: EvalConfig, policy: str, eps: list[Episode]) -> list[Path]:
    """What a policy's results depend on besides the config: the episode and gt files, the scene files
    of the evaluated episodes and, for the checkpoint, its weights, config and spec (a retrained
    checkpoint never reuses the old records)."""
    roles = cfg.roles if cfg.dataset == "rxr" else ("guide",)
    files = [f for _, ep, gt in episode_files(cfg.dataset, cfg.episodes, cfg.split, roles) for f in (ep, gt)]
    files += [f for scene in sorted({e.scene_path for e in eps}) for f in scene_inputs(scene)]
    if cfg.segment is not None:  # the model's weights and label map decide every semantic cell
        files += local_files(cfg.segment.model)
        files += [cfg.segment.label_map] if cfg.segment.label_map is not None else []
    donors = donor_corpus(cfg)
    if policy == "checkpoint:grids_swapped" and donors is not None:  # the grids it swaps in
        files += [donors / "manifest.json"] + shard_files(donors, "samples") + shard_files(donors, "frames")
    if policy.startswith("checkpoint") and cfg.checkpoint is not None:
        files += checkpoint_files(cfg.checkpoint)
        cp = cached(cfg, "checkpoint")  # loaded by _checkpoint for every variant
        if isinstance(cp, CheckpointAgent):  # and the base encoder it loads, when it is a local dir
            files += local_files(cp.policy.base_source)
        if cfg.offline is not None:  # the teacher-forced scores read this corpus's shards
            files += [cfg.offline / "manifest.json"] + shard_files(cfg.offline, "samples")
            files += shard_files(cfg.offline, "frames")
    return [f for f in files if f.is_file()]


class PolicyEval(BatchStage):
    """One policy on one split. Units: the selected episodes; an episode is done when its record exists
    (``episodes/{id}.json``, written atomically), so a killed eval resumes where it stopped."""

    name = "eval"
    unit_label = "episodes"
    unit_fn = evaluate_episode
    locks_out = False  # eval.run holds the lock on the whole eval out dir

    def __init__(
        self,
        cfg: EvalConfig,
        policy: str,
        prompt: PromptConfig,
        obs: Observing,
        threads: int = 0,
        exclude: Set[str] = frozenset(),
    ) -> None:
        self.cfg, self.policy, self.obs = cfg, policy, obs
        self.eps, self.skipped, self.has_gt = _load_episodes(cfg, policy, exclude)
        self.excluded = len(exclude)
        jc = _job_config(cfg, policy, prompt, obs)
        prints = fingerprints(_input_files(cfg, policy, self.eps))
        super().__init__(cfg.out / policy_dir(policy), jc, identity_hash(jc), digest_of(prints), prints)
        self.job = Job(cfg, policy, prompt, obs.sim, self.out, obs, threads)
        self.warnings: list[str] = []
        self.records: list[dict[str, Any]] = []
        """The selected episodes' records once the run finished (for the overview figure)."""

    def plan(self) -> list[Task]:
        maps = {e.episode_id for e in self.eps[: self.cfg.maps]} | set(self.cfg.map_episodes)
        drawn = self.out / "maps"
        return [
            Task(
                self.job,
                e,
                e.episode_id in maps and not (drawn / f"{record_name(e.episode_id)[:-5]}.png").is_file(),
            )
            for e in self.eps
        ]

    def is_done(self, unit: Task) -> bool:
        return unit.episode.episode_id in _load_records(self.out, [unit.episode])

    def has_results(self) -> bool:
        return any((self.out / "episodes").glob("*.json")) or (self.out / "summary.json").is_file()

    def close(self) -> None:
        close_cache()

    def finish(
        self, plan: Sequence[Task], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        cfg, policy, eps = self.cfg, self.policy, self.eps
        done = _load_records(self.out, eps)
        records = [done[e.episode_id] for e in eps if e.episode_id in done]
        skipped = self.skipped + [
            {"split": cfg.split, "episode_id": r["episode_id"], "reason": r["reason"], "detail": r["detail"]}
            for r in results
            if r.get("status") == "skipped"
        ]
        scored = [r for r in records if r.get("ne") is not None]
        summary: dict[str, Any] = {
            "policy": policy,
            "split": cfg.split,
            "dataset": cfg.dataset,
            "strategy": cfg.strategy,
            "dtw": cfg.dtw,
            "episodes_evaluated": len(records),
            "skipped": len(skipped),
            "skip_reasons": _count(s["reason"] for s in skipped),
            "skipped_episodes": skipped,
            "metrics": summarize(scored, cfg.seed) if scored else None,
        }
        if records and not scored:
            summary["note"] = "no goals in this split (a test split): predictions written, no metrics"
        elif not records:
            summary["note"] = "no episode evaluated (see skipped_episodes)"
        elif not self.has_gt:
            summary["note"] = "no gt file: nDTW / SDTW not computed"
        if policy.startswith("checkpoint"):
            summary["checkpoint"] = str(cfg.checkpoint)
        summary["spec_mismatches"] = list(self.obs.mismatches)
        summary["selection_excluded"] = self.excluded
        summary["behaviour"] = behaviour(records)
        summary["warnings"] = self.warnings
        write_outputs(self.out, cfg, policy, records, finite(summary))
        self.records = records
        timing = {k: _median([r[k] for r in records]) for k in ("t_render", "t_sop", "t_model")}
        brief = {k: v for k, v in summary.items() if k != "skipped_episodes"}
        return {**brief, "episodes_resumed": reused, "latency_median_s": timing, "out": str(self.out)}


def _count(items: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items()))


def _median(values: list[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None
