"""``pipeline run eval``: closed-loop evaluation of one or more policies on one split.

Layout of ``out`` (one directory per policy, so baselines sit beside the checkpoint)::

    {out}/summary.json           every policy's summary + the metrics table
    {out}/metrics.md             the table (markdown)
    {out}/{policy}/config.json   the config this directory is bound to (a different one is refused)
    {out}/{policy}/episodes/{id}.json   one record per finished episode (written atomically: resume unit)
    {out}/{policy}/episodes.parquet     per-episode rows
    {out}/{policy}/summary.json         metrics over the selected episodes, skips with reasons
    {out}/{policy}/predictions_r2r.json | predictions_rxr.jsonl   leaderboard formats
    {out}/{policy}/maps/{id}.png        top-down maps (first ``maps`` episodes + ``map_episodes``)

A rerun evaluates only episodes without a record, so a killed eval resumes and ends with the same
summary. Every episode is independent (the random policy is seeded per episode), so the result does not
depend on ``jobs`` or on the executor.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections.abc import Sequence, Set
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from solnav.eval.agents import (
    ABLATIONS,
    POLICIES,
    Agent,
    CheckpointAgent,
    make_agent,
    policy_dir,
    split_policy_name,
)
from solnav.eval.loop import goal_distances, median_timings, run_episode
from solnav.eval.maps import draw_overview
from solnav.eval.metrics import (
    behaviour,
    behaviour_table,
    episode_metrics,
    metric_columns,
    metrics_table,
    paired_difference,
    paired_table,
    summarize,
    unscored_metrics,
)
from solnav.pipeline.config import config_hash, to_dict
from solnav.pipeline.episodes import Episode, episode_files, read_split
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.hashing import digest_of, fingerprints, local_files
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.lock import out_dir_lock
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.obs.segment import SegmentConfig, SegmentedSimulator, cached_segmenter, model_source
from solnav.pipeline.outdir import check_out_dir, entries, refuse_foreign
from solnav.pipeline.report import console
from solnav.pipeline.shards import (
    WriterOptions,
    shard_files,
    write_json_atomic,
    write_shard,
    write_text_atomic,
)
from solnav.pipeline.sim import check_backend
from solnav.pipeline.sim.base import SimConfig, Simulator, resolve_sim
from solnav.pipeline.sim.scene_io import scene_inputs
from solnav.pipeline.spec import ObservationSpec, check_spec
from solnav.pipeline.stage import BatchStage, check_options


@dataclass
class EvalConfig:
    """The ``[eval]`` table."""

    dataset: Literal["r2r", "rxr"] = "r2r"
    episodes: Path = field(default_factory=lambda: Path("data/demo/datasets/R2R_VLNCE_synthetic"))
    scenes: Path = field(default_factory=lambda: Path("data/demo/scene_datasets"))
    split: str = "val_unseen"
    roles: list[str] = field(default_factory=lambda: ["guide"])
    """RxR only; evaluation uses the guide role."""
    languages: list[str] = field(default_factory=list)
    """RxR only; empty = all."""
    out: Path = field(default_factory=lambda: Path("out/demo/eval"))
    policies: list[str] = field(default_factory=lambda: ["checkpoint"])
    """Any of checkpoint, oracle, random, forward, stop, and the checkpoint's closed-loop ablations
    ``checkpoint:grids_swapped`` / ``checkpoint:grids_blank``; each gets its own directory and table row."""
    checkpoint: Path | None = None
    """A train output dir (policy ``checkpoint``)."""
    strategy: Literal["first", "chunk", "chain"] = "first"
    max_steps: int = 500
    success_distance: float = 3.0
    dtw: Literal["exact", "fastdtw"] = "exact"
    resolutions: list[int] | None = None
    """Grid resolutions extracted per step; None: the checkpoint's observation spec (else 6, 4, 2)."""
    color_table: Path | None = None
    """A colour table TOML; None: the one embedded in the checkpoint's spec (else the shipped table)."""
    sim: SimConfig | None = None
    """Simulator settings; None: the checkpoint's observation spec (else the defaults). Given (presets
    resolved as convert does): camera, action space and render mode must equal the spec's."""
    prompt: PromptConfig | None = None
    """None: the checkpoint's (or the default for the baselines). Given: must equal the checkpoint's."""
    segment: SegmentConfig | None = None
    """Semantics from a segmentation model run on each rendered RGB frame (a robot-style stream; needs
    ``sim.render = "full"``) instead of the simulator's labels; the spec's ``semantic_source``."""
    allow_spec_mismatch: list[str] = field(default_factory=list)
    """Observation spec keys (``actions.turn_deg``, or a section such as ``camera``) allowed to differ
    from the checkpoint's: a deliberate mismatch, recorded in the summary as ``spec_mismatches``."""
    seed: int = 0
    forward_steps: int = 37
    random_probs: list[float] = field(default_factory=lambda: [0.02, 0.15, 0.15, 0.68])
    limit: int = 0
    """Evaluate only the first N episodes of the split (0: all)."""
    episode_ids: list[str] = field(default_factory=list)
    """Evaluate only these episodes (empty: all)."""
    maps: int = 5
    """Draw top-down maps for the first N episodes."""
    map_episodes: list[str] = field(default_factory=list)
    """... and for these episode ids."""
    offline: Path | None = None
    """A convert output dir: also score the checkpoint teacher-forced on its samples of ``split``."""
    donors: Path | None = None
    """The corpus whose ``split`` samples ``checkpoint:grids_swapped`` takes grids from (None:
    ``offline``)."""
    offline_prompts: Literal["auto", "stored", "frames"] = "auto"
    offline_limit: int = 0
    reads_samples: int = 400
    """With ``offline``: also the reading report on that many seeded samples of the corpus split (step-0
    accuracy with each prompt part taken from another sample; 0: not measured)."""
    selection_episodes: Literal["exclude", "include"] = "exclude"
    """Episodes of ``split`` that picked the checkpoint (its ``train.selection`` held-out set, read from
    the checkpoint's metrics.json): left out of every policy's numbers, or ``include``d (optimistic)."""

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise PipelineError(f"eval.max_steps: expected >= 1, got {self.max_steps}")
        if self.success_distance <= 0:
            raise PipelineError(f"eval.success_distance: expected > 0, got {self.success_distance}")
        if not self.policies:
            raise PipelineError("eval.policies: empty; name at least one of " + ", ".join(POLICIES))
        for p in self.policies:
            split_policy_name(p)
        if len(set(self.policies)) != len(self.policies):
            raise PipelineError(f"eval.policies: listed twice in {self.policies}")
        if self.limit < 0:
            raise PipelineError(f"eval.limit: expected >= 0, got {self.limit}")


# Keys that choose which episodes are scored or drawn; they do not change any episode's result, so a
# rerun with other values reuses the finished records.
_SELECTION_KEYS = (
    "policies",
    "limit",
    "episode_ids",
    "maps",
    "map_episodes",
    "checkpoint",
    "offline",
    "offline_prompts",
    "offline_limit",
    "reads_samples",
    "selection_episodes",
)


# --- worker side -------------------------------------------------------------------------------------

_CACHE: dict[str, Any] = {}
"""Per process: the open simulator (and scene) and the built policies, reused across tasks so a worker
loads each scene and each model once."""


@dataclass(frozen=True)
class Observing:
    """How eval observes: the simulator, grids and colour table every policy runs with, resolved from
    the eval config and the checkpoint's observation spec (:func:`resolve_observing`)."""

    sim: SimConfig
    resolutions: tuple[int, ...]
    color_rules: dict[str, Any] | None
    spec: ObservationSpec | None
    """The checkpoint's spec (None: no checkpoint, or one without a spec)."""
    mismatches: tuple[dict[str, Any], ...] = ()
    """Differences from the spec that ``eval.allow_spec_mismatch`` let through."""


@dataclass(frozen=True)
class _Job:
    """Everything a worker needs for one policy (pickled once per task; small)."""

    cfg: EvalConfig
    policy: str
    prompt: PromptConfig
    sim: SimConfig
    out: Path
    obs: Observing
    threads: int = 0
    """Torch CPU threads per worker (0: torch's default). Pool workers get cores / jobs each: with the
    default every worker starts one thread per core and they slow each other down several-fold."""


@dataclass(frozen=True)
class _Task:
    job: _Job
    episode: Episode
    draw_map: bool

    @property
    def unit_id(self) -> str:
        return self.episode.episode_id

    size = 1


def _open_scene(sim_cfg: SimConfig, scene_path: Path) -> Simulator:
    """This process's simulator for ``sim_cfg`` (made once) with ``scene_path`` open (loaded once)."""
    from solnav.pipeline.sim import make_simulator

    key = config_hash(sim_cfg)
    if _CACHE.get("sim_key") != key:
        close_cache()
        _CACHE["sim"] = make_simulator(sim_cfg)
        _CACHE["sim_key"] = key
    sim = _CACHE["sim"]
    if _CACHE.get("scene") != scene_path:
        _CACHE.pop("scene", None)
        sim.open_scene(scene_path)
        _CACHE["scene"] = scene_path
    return sim


def _agent_key(cfg: EvalConfig, name: str) -> str:
    return f"policy:{name}:{cfg.checkpoint}:{cfg.seed}:{cfg.forward_steps}:{cfg.random_probs}:{cfg.split}"


def _cached_agent(cfg: EvalConfig, name: str, threads: int = 0) -> Agent:
    """The agent of an ``eval.policies`` entry, built once per process (a checkpoint loads its model
    once), shared by the driver and the inline executor's tasks."""
    key = _agent_key(cfg, name)
    if key not in _CACHE:
        if name.startswith("checkpoint") and threads > 0:
            import torch

            torch.set_num_threads(threads)
        _CACHE[key] = make_agent(
            name,
            checkpoint=cfg.checkpoint,
            seed=cfg.seed,
            forward_steps=cfg.forward_steps,
            random_probs=tuple(cfg.random_probs),
            donors=_donors(cfg),
            split=cfg.split,
        )
    return _CACHE[key]


def _donors(cfg: EvalConfig) -> Path | None:
    """The corpus ``checkpoint:grids_swapped`` takes grids from."""
    return cfg.donors if cfg.donors is not None else cfg.offline


def close_cache() -> None:
    """Close this process's simulator (the inline executor runs tasks in the main process)."""
    sim = _CACHE.pop("sim", None)
    _CACHE.pop("sim_key", None)
    _CACHE.pop("scene", None)
    if sim is not None:
        sim.close()


def _color_table(rules: dict[str, Any] | None) -> Any:
    """The colour table a job names (rebuilt once per process; None: the shipped table)."""
    if rules is None:
        return None
    from solnav.pipeline.obs.colors import color_table_from_dict

    key = json.dumps(rules, sort_keys=True)
    if _CACHE.get("color_table_key") != key:
        _CACHE["color_table"] = color_table_from_dict(rules, "eval colour table")
        _CACHE["color_table_key"] = key
    return _CACHE["color_table"]


def record_name(episode_id: str) -> str:
    """File-system-safe record name for an episode id."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", episode_id) + ".json"


def evaluate_episode(task: _Task, tick: Any = None) -> dict[str, Any]:
    """Task function: one episode, closed loop; writes its record and returns it (or a skip)."""
    job, ep = task.job, task.episode
    cfg = job.cfg
    base = {
        "episode_id": ep.episode_id,
        "trajectory_id": ep.trajectory_id,
        "instruction_id": ep.instruction_id,
        "scene": ep.scene,
        "split": ep.split,
        "language": ep.language,
        "policy": job.policy,
        "strategy": cfg.strategy,
    }
    try:
        sim = _open_scene(job.sim, ep.scene_path)
        if cfg.segment is not None:
            sim = SegmentedSimulator(sim, cached_segmenter(cfg.segment))
        agent = _cached_agent(job.cfg, job.policy, job.threads)
        trace = run_episode(
            sim,
            ep,
            agent,
            job.prompt,
            strategy=cfg.strategy,
            max_steps=cfg.max_steps,
            resolutions=job.obs.resolutions,
            color_table=_color_table(job.obs.color_rules),
        )
        metrics = unscored_metrics(len(trace.actions))
        if ep.goals:
            dist = goal_distances(sim, trace.positions, ep.goals[0])
            metrics = episode_metrics(
                trace.positions, dist, trace.stop_called, ep.gt_locations, cfg.success_distance, cfg.dtw,
                d0=ep.geodesic_distance,
            )  # fmt: skip
    except SetupError:  # a model or backend that cannot load is the job's fault: it stops the eval
        raise
    except PipelineError as exc:
        if tick:
            tick(1)
        return {**base, "status": "skipped", "reason": "episode_error", "detail": str(exc)}
    timing = median_timings(trace.timings)
    record = {
        **base,
        "status": "ok",
        **metrics,
        "stop_called": trace.stop_called,
        "collisions": trace.collisions,
        "queries": trace.queries,
        "positions": trace.positions,
        "headings": trace.headings,
        "actions": trace.actions,
        "t_render": timing["render"],
        "t_sop": timing["sop"],
        "t_model": timing["model"],
    }
    if task.draw_map:  # before the record: a run killed in between redraws it on resume
        from solnav.eval.maps import draw_episode_map

        draw_episode_map(
            sim,
            ep,
            record,
            job.out / "maps" / f"{record_name(ep.episode_id)[:-5]}.png",
            success_distance=cfg.success_distance,
        )
    write_json_atomic(job.out / "episodes" / record_name(ep.episode_id), record)
    if tick:
        tick(1)
    return record


# --- driver side -------------------------------------------------------------------------------------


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
    for k in _SELECTION_KEYS:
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
        d["donors"] = str(_donors(cfg))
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


_ROW_FIELDS: list[tuple[str, pa.DataType]] = [
    ("episode_id", pa.string()),
    ("trajectory_id", pa.string()),
    ("instruction_id", pa.string()),
    ("scene", pa.dictionary(pa.int32(), pa.string())),
    ("split", pa.dictionary(pa.int32(), pa.string())),
    ("language", pa.dictionary(pa.int32(), pa.string())),
    ("policy", pa.dictionary(pa.int32(), pa.string())),
    ("strategy", pa.dictionary(pa.int32(), pa.string())),
    *metric_columns(),
    ("stop_called", pa.bool_()),
    ("collisions", pa.int32()),
    ("queries", pa.int32()),
    ("t_render", pa.float64()),
    ("t_sop", pa.float64()),
    ("t_model", pa.float64()),
    ("actions", pa.list_(pa.int8())),
    ("positions", pa.list_(pa.list_(pa.float32(), 3))),
    ("headings", pa.list_(pa.float32())),
]
EPISODES_SCHEMA = pa.schema(
    [pa.field(n, t) for n, t in _ROW_FIELDS], metadata={"solnav.schema": "eval_episodes"}
)


def _write_outputs(
    out: Path, cfg: EvalConfig, policy: str, records: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    table = pa.Table.from_pylist(
        [{n: r.get(n) for n, _ in _ROW_FIELDS} for r in records], schema=EPISODES_SCHEMA
    )
    write_shard(out, "episodes.parquet", [table], EPISODES_SCHEMA, WriterOptions())
    write_json_atomic(out / "summary.json", summary)
    if cfg.dataset == "r2r":
        preds = {
            r["episode_id"]: [
                {"position": p, "heading": h, "stop": bool(r["stop_called"]) and i == len(r["positions"]) - 1}
                for i, (p, h) in enumerate(zip(r["positions"], r["headings"], strict=True))
            ]
            for r in records
        }
        write_json_atomic(out / "predictions_r2r.json", preds)
    else:
        lines = []
        for r in records:
            path = [r["positions"][0]]
            for p in r["positions"][1:]:
                if p != path[-1]:
                    path.append(p)
            iid = int(r["instruction_id"]) if r["instruction_id"].isdigit() else r["instruction_id"]
            lines.append({"instruction_id": iid, "path": path})
        lines.sort(key=lambda x: (isinstance(x["instruction_id"], str), x["instruction_id"]))
        write_text_atomic(out / "predictions_rxr.jsonl", "".join(json.dumps(x) + "\n" for x in lines))


def _finite(x: Any) -> Any:
    """JSON has no inf: write unreachable distances as null-safe strings."""
    if isinstance(x, float) and not math.isfinite(x):
        return "inf" if x > 0 else "-inf"
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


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
    donors = _donors(cfg)
    if policy == "checkpoint:grids_swapped" and donors is not None:  # the grids it swaps in
        files += [donors / "manifest.json"] + shard_files(donors, "samples") + shard_files(donors, "frames")
    if policy.startswith("checkpoint") and cfg.checkpoint is not None:
        files += checkpoint_files(cfg.checkpoint)
        cp = _CACHE.get(_agent_key(cfg, "checkpoint"))  # loaded by _checkpoint for every variant
        if isinstance(cp, CheckpointAgent):  # and the base encoder it loads, when it is a local dir
            files += local_files(cp.policy.base_source)
        if cfg.offline is not None:  # the teacher-forced scores read this corpus's shards
            files += [cfg.offline / "manifest.json"] + shard_files(cfg.offline, "samples")
            files += shard_files(cfg.offline, "frames")
    return [f for f in files if f.is_file()]


def checkpoint_files(root: Path) -> list[Path]:
    """Every file of a train output a policy loads (weights, configs, spec, tokenizer), not the Trainer's
    intermediate ``checkpoints/``, caches, logs or the lock."""
    skip = ("checkpoints", ".cache", "_logs", ".lock")
    return sorted(
        p for p in Path(root).rglob("*") if p.is_file() and p.relative_to(root).parts[0] not in skip
    )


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
        super().__init__(cfg.out / policy_dir(policy), jc, config_hash(jc), digest_of(prints), prints)
        self.job = _Job(cfg, policy, prompt, obs.sim, self.out, obs, threads)
        self.warnings: list[str] = []
        self.records: list[dict[str, Any]] = []
        """The selected episodes' records once the run finished (for the overview figure)."""

    def plan(self) -> list[_Task]:
        maps = {e.episode_id for e in self.eps[: self.cfg.maps]} | set(self.cfg.map_episodes)
        drawn = self.out / "maps"
        return [
            _Task(
                self.job,
                e,
                e.episode_id in maps and not (drawn / f"{record_name(e.episode_id)[:-5]}.png").is_file(),
            )
            for e in self.eps
        ]

    def is_done(self, unit: _Task) -> bool:
        return unit.episode.episode_id in _load_records(self.out, [unit.episode])

    def has_results(self) -> bool:
        return any((self.out / "episodes").glob("*.json")) or (self.out / "summary.json").is_file()

    def close(self) -> None:
        close_cache()

    def finish(
        self, plan: Sequence[_Task], results: list[Any], *, written: int, reused: int, work_s: float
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
        _write_outputs(self.out, cfg, policy, records, _finite(summary))
        self.records = records
        timing = {k: _median([r[k] for r in records]) for k in ("t_render", "t_sop", "t_model")}
        brief = {k: v for k, v in summary.items() if k != "skipped_episodes"}
        return {**brief, "episodes_resumed": reused, "latency_median_s": timing, "out": str(self.out)}


def _run_policy(
    cfg: EvalConfig,
    policy: str,
    prompt: PromptConfig,
    obs: Observing,
    *,
    progress: bool,
    jobs: int,
    executor: str,
    address: str | None,
    warnings: list[str],
    exclude: set[str],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One policy's summary and episode records."""
    threads = max(1, (os.cpu_count() or 1) // jobs) if executor == "local" and jobs > 1 else 0
    stage = PolicyEval(cfg, policy, prompt, obs, threads, exclude)
    stage.warnings = warnings
    summary = stage.run(progress=progress, executor=executor, jobs=jobs, address=address)
    summary.pop("seconds", None)
    return summary, stage.records


def _count(items: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items()))


def _median(values: list[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def _absolute(cfg: EvalConfig) -> EvalConfig:
    def a(p: Path | None) -> Path | None:
        return None if p is None else Path(p).expanduser().absolute()

    return dataclasses.replace(
        cfg,
        episodes=a(cfg.episodes),
        scenes=a(cfg.scenes),
        out=a(cfg.out),
        checkpoint=a(cfg.checkpoint),
        color_table=a(cfg.color_table),
        offline=a(cfg.offline),
        donors=a(cfg.donors),
    )


_OVERRIDE_HINT = (
    "set eval.allow_spec_mismatch = ['{key}'] to evaluate with it anyway (recorded in the summary)"
)


def resolve_observing(cfg: EvalConfig, checkpoint: CheckpointAgent | None) -> tuple[Observing, PromptConfig]:
    """Simulator, grids, colour table and prompt for this eval: what the config names, else the
    checkpoint's observation spec; a named setting that differs from the spec is refused (exit 2, key and
    both values) unless ``eval.allow_spec_mismatch`` lists its key."""
    from solnav.pipeline.obs.colors import load_color_table

    spec = checkpoint.policy.spec if checkpoint is not None else None
    if cfg.sim is not None:
        sim = resolve_sim(cfg.sim)
    else:
        sim = spec.sim_config() if spec is not None else resolve_sim(SimConfig())
    default_res = spec.resolutions if spec is not None else (6, 4, 2)
    resolutions = tuple(cfg.resolutions) if cfg.resolutions else tuple(default_res)
    if cfg.color_table is not None:
        table = load_color_table(cfg.color_table)
    else:
        table = spec.color_table_object() if spec is not None else None
    prompt = cfg.prompt or (checkpoint.prompt_config if checkpoint is not None else PromptConfig())
    if cfg.segment is not None and sim.render != "full":
        raise PipelineError(f"eval.segment: the model needs full frames; eval.sim.render is {sim.render!r}")
    mismatches: list[dict[str, Any]] = []
    if spec is not None:
        mine = ObservationSpec.from_settings(sim, resolutions, table, prompt)
        if cfg.segment is not None:
            mine = mine.with_changes(semantic_source=model_source(cfg.segment.model))
        mismatches = check_spec(
            spec,
            mine,
            what="eval",
            reference=f"checkpoint {cfg.checkpoint}",
            key_prefix="eval.",
            allow=cfg.allow_spec_mismatch,
            hint=_OVERRIDE_HINT,
        )
    rules = table.to_dict() if table is not None else None
    return Observing(sim, resolutions, rules, spec, tuple(mismatches)), prompt


PAIRED_BASELINES = ("stop", "random")
"""Baselines every other policy is compared with, episode by episode."""


def paired_against_baselines(records: dict[str, list[dict[str, Any]]], seed: int = 0) -> dict[str, Any]:
    """``{policy: {baseline: paired_difference}}`` for every policy against ``stop`` and ``random`` when
    they ran on the same split: differences on the same episodes, with paired bootstrap intervals."""
    out: dict[str, Any] = {}
    for name, rows in records.items():
        if name in PAIRED_BASELINES or name == "oracle":
            continue
        against = {b: paired_difference(rows, records[b], seed) for b in PAIRED_BASELINES if b in records}
        if against:
            out[name] = against
    return out


def max_steps_warnings(cfg: EvalConfig) -> list[str]:
    """A warning when ``max_steps`` is below the longest gt path of the split: those episodes cannot be
    completed even by the expert (the oracle's SR drops, a checkpoint's too, silently otherwise)."""
    roles = cfg.roles if cfg.dataset == "rxr" else ("guide",)
    split = read_split(
        cfg.dataset, cfg.episodes, cfg.split, cfg.scenes, roles=roles, languages=cfg.languages or None,
        need_actions=True, require_gt=False,
    )  # fmt: skip
    lengths = [len(e.gt_actions) for e in split.episodes if e.gt_actions]
    longer = sum(n > cfg.max_steps for n in lengths)
    if not longer:
        return []
    return [
        f"eval.max_steps={cfg.max_steps} is below the longest gt path of split {cfg.split!r} "
        f"({max(lengths)} actions): {longer} of {len(lengths)} episodes cannot be completed even by the "
        "expert"
    ]


def _check_donors(cfg: EvalConfig) -> None:
    """``checkpoint:grids_swapped`` needs a corpus with samples and frames of the split: checked before
    anything is evaluated (a missing one is a config fault, never a per-episode skip)."""
    if "checkpoint:grids_swapped" not in cfg.policies:
        return
    from solnav.pipeline.corpus import Corpus

    donors = _donors(cfg)
    if donors is None:
        raise PipelineError(
            "eval.policies: 'checkpoint:grids_swapped' needs a corpus to take grids from "
            "(set eval.offline or eval.donors)"
        )
    corpus = Corpus.open(donors)
    if cfg.split not in corpus.splits or not corpus.frame_files(cfg.split):
        raise PipelineError(f"eval.donors: {donors} has no samples and frames of split {cfg.split!r}")


def _checkpoint(cfg: EvalConfig) -> CheckpointAgent | None:
    """The trained policy, loaded once in this process (workers load their own)."""
    if not any(p.startswith("checkpoint") for p in cfg.policies):
        return None
    cp = _cached_agent(cfg, "checkpoint")
    assert isinstance(cp, CheckpointAgent)
    return cp


SUMMARY_FILES = ("summary.json", "metrics.md", "overview.png")
"""What eval writes beside the policies' directories."""


def check_eval_out(out: Path) -> None:
    """The eval out dir holds one directory per policy (each checked as any stage's output is) and the
    tables eval writes beside them once a policy has run there; anything else is refused, read only."""
    if out.exists() and not out.is_dir():
        raise PipelineError(f"{out}: not a directory (an output directory is needed)")
    dirs = [policy_dir(p) for p in (*POLICIES, *(f"checkpoint:{a}" for a in ABLATIONS))]
    claimed = [check_out_dir(out / d, "eval") for d in dirs]
    if out.is_dir():
        ours = set(dirs) | (set(SUMMARY_FILES) if any(claimed) else set())
        refuse_foreign(out, [n for n in entries(out) if n not in ours], "eval")


OFFLINE_BATCH = 8
"""Batch size of the teacher-forced scores (predictions do not depend on it)."""


def _offline(cfg: EvalConfig, data: Path, cp: CheckpointAgent) -> dict[str, Any]:
    """The checkpoint's teacher-forced scores on ``eval.offline`` (:meth:`Policy.score`, the one offline
    scorer) and its reading report, written to ``checkpoint/offline.json``."""
    from solnav.pipeline.corpus import Corpus

    corpus = Corpus.open(data)
    scores = cp.policy.score(
        corpus,
        cfg.split,
        limit=cfg.offline_limit,
        batch_size=OFFLINE_BATCH,
        allow=cfg.allow_spec_mismatch,
        prompts=cfg.offline_prompts,
    )
    if cfg.reads_samples:
        scores["reads"] = cp.policy.reads(
            corpus, cfg.split, limit=cfg.reads_samples, seed=cfg.seed,
            allow=cfg.allow_spec_mismatch, include_selection=cfg.selection_episodes == "include",
        )  # fmt: skip
    write_json_atomic(cfg.out / "checkpoint" / "offline.json", scores)
    return scores


def run(
    cfg: EvalConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Evaluate every policy of ``cfg.policies``; returns the summaries and the metrics table."""
    cfg = _absolute(cfg)
    check_options(executor, jobs)
    if not cfg.episodes.is_dir():
        raise PipelineError(f"eval.episodes: {cfg.episodes}: not a directory")
    if not cfg.scenes.is_dir():
        raise PipelineError(f"eval.scenes: {cfg.scenes}: not a directory")
    cp = _checkpoint(cfg)
    _check_donors(cfg)
    obs, prompt = resolve_observing(cfg, cp)
    check_backend(obs.sim)  # what every episode loads, loaded once before anything is written
    if cfg.segment is not None:
        cached_segmenter(cfg.segment)
    check_eval_out(cfg.out)
    exclude, selection_warnings = selection_holdout(cfg)
    warnings = max_steps_warnings(cfg) + selection_warnings
    for w in warnings if progress else []:
        console.print(f"[yellow]eval: {w}[/]")
    with out_dir_lock(cfg.out, wait=wait):
        summaries, records = {}, {}
        for policy in cfg.policies:
            summaries[policy], records[policy] = _run_policy(
                cfg, policy, prompt, obs, progress=progress, jobs=jobs, executor=executor, address=address,
                warnings=warnings, exclude=exclude,
            )  # fmt: skip
        if cfg.offline is not None and cp is not None and "checkpoint" in summaries:
            summaries["checkpoint"]["offline"] = _offline(cfg, cfg.offline, cp)
        paired = paired_against_baselines(records, cfg.seed)
        table = metrics_table({p: s["metrics"] or {} for p, s in summaries.items()})
        table += "\n" + behaviour_table({p: s["behaviour"] for p, s in summaries.items()})
        if paired:
            table += "\n" + paired_table(paired)
        if "checkpoint" in summaries and "reads" in (summaries["checkpoint"].get("offline") or {}):
            from solnav.pipeline.policy.reads import reading_table

            table += "\nwhat the checkpoint reads (teacher-forced):\n\n"
            table += reading_table(summaries["checkpoint"]["offline"]["reads"])
        header = f"{cfg.dataset} {cfg.split}, strategy {cfg.strategy}, dtw {cfg.dtw}\n\n"
        write_text_atomic(cfg.out / "metrics.md", header + table)
        draw_overview(
            records, cfg.out / "overview.png",
            success_distance=cfg.success_distance, title=f"{cfg.dataset} {cfg.split}",
        )  # fmt: skip
        result = {
            "out": str(cfg.out),
            "split": cfg.split,
            "strategy": cfg.strategy,
            "warnings": warnings,
            "selection_excluded": sorted(exclude),
            "spec_mismatches": list(obs.mismatches),
            "policies": {p: _finite(s) for p, s in summaries.items()},
            "paired": _finite(paired),
            "table": table,
        }
        write_json_atomic(cfg.out / "summary.json", {k: v for k, v in result.items() if k != "out"})
    if not any(s["episodes_evaluated"] for s in summaries.values()):
        reasons = {p: s["skip_reasons"] for p, s in summaries.items()}
        raise PipelineError(
            f"{cfg.out}: no episode of split {cfg.split!r} was evaluated (eval.limit / eval.episode_ids "
            f"select none, or every episode was skipped: {reasons}); see summary.json"
        )
    return result
