"""The worker side of ``pipeline run eval``: one task per episode, closed loop, with the simulator, scene,
agents and colour table kept per process across tasks."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from solnav.eval.agents import Agent, make_agent
from solnav.eval.config import EvalConfig, donor_corpus
from solnav.eval.loop import goal_distances, median_timings, run_episode
from solnav.eval.metrics import episode_metrics, unscored_metrics
from solnav.eval.observing import Observing
from solnav.pipeline.config import config_hash
from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.obs.segment import SegmentedSimulator, cached_segmenter
from solnav.pipeline.shards import write_json_atomic
from solnav.pipeline.sim.base import SimConfig, Simulator

_CACHE: dict[str, Any] = {}
"""Per process: the open simulator (and scene), the built agents and the colour table, reused across
tasks so a worker loads each scene and each model once."""


@dataclass(frozen=True)
class Job:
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
class Task:
    """One episode of one policy (the stage's unit), and whether to draw its map."""

    job: Job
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


def cached_agent(cfg: EvalConfig, name: str, threads: int = 0) -> Agent:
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
            donors=donor_corpus(cfg),
            split=cfg.split,
        )
    return _CACHE[key]


def cached(cfg: EvalConfig, name: str) -> Agent | None:
    """The agent :func:`cached_agent` built in this process for ``name``, if it did."""
    return _CACHE.get(_agent_key(cfg, name))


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


def evaluate_episode(task: Task, tick: Any = None) -> dict[str, Any]:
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
        agent = cached_agent(job.cfg, job.policy, job.threads)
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
