"""The worker side of ``pipeline run dagger``: roll a checkpoint out on one shard's episodes, mixed with
the expert, and write every visited state with the expert's chunk as its label.

One episode (:func:`rollout`), the DAgger rule of StreamVLN's collector (``streamvln_dagger.py``), step
by step:

1. render the state the agent is in and extract its grids (the same code as convert and eval);
2. ask the expert (:class:`~solnav.pipeline.sim.follow.WaypointExpert`) for its 4-action chunk from this
   state: that chunk is the row's label, whoever acts;
3. pick who acts: a turn lasts ``turn_steps`` actions (a chunk); the expert takes a turn with
   probability ``beta``, else the policy acts under its execution strategy (``first`` / ``chunk`` /
   ``chain``, as in eval);
4. the takeover rule: when the policy stops far from the goal (``takeover_stop_distance``), or its
   actions have differed from the expert's too often on this leg of the path (``takeover_error_ratio``
   of the leg's expected length, or more than ``takeover_max_errors``), the expert acts and keeps control
   until the next waypoint is passed; a STOP of the policy elsewhere is replaced by the expert's action,
   so only the goal ends an episode (or ``max_steps``);
5. passing a waypoint gives control back to the mixing rule.

The keep-filter then decides whether the episode is written (:func:`keep_reason`).
"""

from __future__ import annotations

import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from solnav.pipeline.corpus import FRAMES, SAMPLES, CorpusShard, CorpusWriter
from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.obs.actions import CHUNK_SIZE, Action
from solnav.pipeline.obs.grids import Frame, extract_grids
from solnav.pipeline.obs.prompt import frame_steps, previous_actions
from solnav.pipeline.policy.strategy import ChunkExecutor
from solnav.pipeline.shards import frames_schema
from solnav.pipeline.sim.base import Pose, Simulator
from solnav.pipeline.sim.follow import WaypointExpert
from solnav.pipeline.sim.replay import Replay
from solnav.stages.convert_rows import frames_table, samples_table
from solnav.stages.convert_rows import samples_schema as convert_samples_schema
from solnav.stages.sources import Trajectory
from solnav.stages.sources.vlnce import scene_simulator

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig
    from solnav.stages.dagger import DaggerConfig

STAGE = "dagger"
EXPERT = "expert"
POLICY = "policy"

DEFAULT_EPISODE_LENGTH = 60
"""The expected length of an episode without gt actions (StreamVLN's ``DEFAULT_EPISODE_LENGTH``)."""

PROVENANCE = (
    pa.field("dagger_round", pa.int32(), nullable=False),
    pa.field("beta", pa.float32(), nullable=False),
    pa.field("actor", pa.dictionary(pa.int32(), pa.string()), nullable=False),
    pa.field("expert_waypoint", pa.int32(), nullable=False),
    pa.field("checkpoint_sha256", pa.dictionary(pa.int32(), pa.string()), nullable=False),
)
"""Per sample: the round, its beta, who chose the action executed at this step (``policy`` or
``expert``), the reference-path waypoint the expert aimed at (the label is reproducible from the
frame's pose and it) and the content hash of the checkpoint that acted."""


@dataclass
class Rollout:
    """One episode as collected: the replay convert's row builders take, and per step the expert's
    chunk, the actor and the waypoint aimed at."""

    replay: Replay
    path: list[np.ndarray]
    """The waypoints the expert aimed along (the reference path, else the goals)."""
    goal: np.ndarray
    labels: list[list[int]] = field(default_factory=list)
    actors: list[str] = field(default_factory=list)
    waypoints: list[int] = field(default_factory=list)
    takeovers: int = 0
    stops_replaced: int = 0
    reached_goal: bool = False


# --- per process: the simulator and the policy ----------------------------------------------------

_POLICIES: dict[str, Any] = {}


def cached_policy(checkpoint: Path, threads: int = 0) -> Any:
    """The checkpoint's :class:`~solnav.pipeline.policy.checkpoint.Policy`, loaded once per process."""
    key = str(Path(checkpoint).absolute())
    if key not in _POLICIES:
        from solnav.pipeline.policy.checkpoint import Policy

        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        _POLICIES[key] = Policy.from_pretrained(checkpoint)
    return _POLICIES[key]


def episode_rng(seed: int, round_: int, episode_id: str) -> np.random.Generator:
    """The mixing draws of one episode: the same whichever worker runs it, in whatever order."""
    return np.random.default_rng([seed, round_, zlib.crc32(episode_id.encode())])


# --- one episode -----------------------------------------------------------------------------------


class _Mixer:
    """Who acts at each step: the takeover, the current turn, or the beta draw (the module docstring)."""

    def __init__(self, cfg: DaggerConfig, beta: float, leg_length: float, rng: np.random.Generator) -> None:
        self.cfg, self.beta, self.leg, self.rng = cfg, beta, leg_length, rng
        self.turn = EXPERT
        self.turn_left = 0
        self.forced = False
        self.errors = 0

    def waypoint_passed(self) -> None:
        """A passed waypoint ends a takeover and the current turn: the next step draws again."""
        self.forced = False
        self.turn_left = 0

    def actor(self) -> str:
        if self.forced:
            return EXPERT
        if self.turn_left == 0:
            self.turn = EXPERT if self.rng.random() < self.beta else POLICY
            self.turn_left = self.cfg.turn_steps
        self.turn_left -= 1
        return self.turn

    def strays(self, action: int, expert: int, goal_distance: float) -> bool:
        """Count a policy action that differs from the expert's; whether the takeover rule fires."""
        if action != expert:
            self.errors += 1
        c = self.cfg
        stray = (
            (action == Action.STOP and goal_distance >= c.takeover_stop_distance)
            or self.errors / self.leg > c.takeover_error_ratio
            or self.errors > c.takeover_max_errors
        )
        if stray:
            self.forced = True
            self.errors = 0
        return stray


def _observe(sim: Simulator, ccfg: ConvertConfig, color_table: Any) -> Frame:
    obs = sim.render()
    return extract_grids(obs.rgb, obs.depth, obs.semantic, obs.semantic_table, ccfg.resolutions, color_table)


def _policy_chunk(policy: Any, ep: Episode, frames: list[Frame], actions: list[int], t: int) -> list[int]:
    pcfg = policy.prompt_config
    prompt = policy.render(
        [frames[s] for s in frame_steps(t, pcfg)], ep.instruction, previous_actions(actions, t, pcfg)
    )
    chunks, _ = policy.predict([prompt])
    return [int(a) for a in np.asarray(chunks)[0]]


def rollout(
    sim: Simulator, ep: Episode, policy: Any, cfg: DaggerConfig, ccfg: ConvertConfig, color_table: Any
) -> Rollout:
    """One episode, mixed policy and expert, every visited state labelled (the module docstring)."""
    t0 = time.perf_counter()
    start = Pose(np.asarray(ep.start_position, dtype=np.float64), float(ep.start_yaw))
    sim.set_pose(start)
    expert = WaypointExpert(sim, ep.reference_path or ep.goals, cfg.mid_goal_radius, cfg.goal_radius)
    legs = max(1, len(expert.path) - 1)
    length = len(ep.gt_actions) if ep.gt_actions else DEFAULT_EPISODE_LENGTH
    mixer = _Mixer(
        cfg, cfg.beta_value, max(1, length // legs), episode_rng(cfg.seed, cfg.round, ep.episode_id)
    )
    executor = ChunkExecutor(cfg.strategy)
    goal = np.asarray(ep.goals[0] if ep.goals else expert.path[-1], dtype=np.float64)
    out = Rollout(Replay([], [], [], start.position, {}), expert.path, goal)
    rep, wp = out.replay, expert.first
    for t in range(cfg.max_steps):
        pose = sim.get_pose()
        rep.poses.append((np.asarray(pose.position, dtype=np.float64).copy(), float(pose.yaw)))
        rep.frames.append(_observe(sim, ccfg, color_table))
        label, aimed = expert.chunk(wp, CHUNK_SIZE)
        if aimed != wp:
            wp = aimed
            mixer.waypoint_passed()
        mine = None
        if policy is not None and executor.wants_query:
            mine = _policy_chunk(policy, ep, rep.frames, rep.actions, t)
        planned = executor.action(mine) if policy is not None else label[0]
        actor = mixer.actor() if policy is not None else EXPERT
        action = label[0] if actor == EXPERT else planned
        if actor == POLICY and label[0] != Action.STOP:
            far = float(sim.geodesic_distance(pose.position, goal)) if action == Action.STOP else 0.0
            if mixer.strays(action, label[0], far):
                out.takeovers += 1
                actor, action = EXPERT, label[0]
            elif action == Action.STOP:  # only the goal ends an episode
                out.stops_replaced += 1
                actor, action = EXPERT, label[0]
        if label[0] == Action.STOP:  # at the goal: the episode ends whoever acts
            actor = actor if action == Action.STOP else EXPERT
            action = int(Action.STOP)
        rep.actions.append(int(action))
        out.labels.append(label)
        out.actors.append(actor)
        out.waypoints.append(wp)
        if action == Action.STOP:
            out.reached_goal = True
            break
        sim.step(Action(action))
    rep.final_position = np.asarray(sim.get_pose().position, dtype=np.float64).copy()
    rep.timing["rollout_s"] = time.perf_counter() - t0
    return out


def episode_outcome(sim: Simulator, out: Rollout) -> dict[str, Any]:
    """What the keep-filter and the manifest need: the distance left to the goal, the path walked, the
    reference path's length and their ratio, who acted how often."""
    positions = [p for p, _ in out.replay.poses] + [out.replay.final_position]
    walked = float(sum(np.linalg.norm(b - a) for a, b in zip(positions, positions[1:], strict=False)))
    ref = out.path
    reference = float(sum(np.linalg.norm(b - a) for a, b in zip(ref, ref[1:], strict=False)))
    left = float(sim.geodesic_distance(out.replay.final_position, out.goal))
    actors = Counter(out.actors)
    return {
        "steps": len(out.replay.actions),
        "distance_to_goal": round(left, 4),
        "path_length": round(walked, 4),
        "reference_length": round(reference, 4),
        "relative_path_length": round(reference / walked, 4) if walked > 0 else None,
        "policy_steps": actors.get(POLICY, 0),
        "expert_steps": actors.get(EXPERT, 0),
        "takeovers": out.takeovers,
        "stops_replaced": out.stops_replaced,
        "reached_goal": out.reached_goal,
    }


def keep_reason(cfg: DaggerConfig, outcome: dict[str, Any]) -> str | None:
    """None if the episode is kept, else why not. StreamVLN's filter: the episode ends within
    ``keep_goal_radius`` of the goal, and its relative path length (reference length / walked length)
    is below ``keep_ratio_takeover`` when the expert had to take over, below ``keep_ratio`` otherwise:
    an episode the policy walked as efficiently as the reference teaches it nothing new."""
    if outcome["distance_to_goal"] >= cfg.keep_goal_radius:
        return "not_at_goal"
    ratio = outcome["relative_path_length"]
    limit = cfg.keep_ratio_takeover if outcome["takeovers"] else cfg.keep_ratio
    if ratio is not None and ratio >= limit:
        return "too_efficient"
    return None


# --- the unit of work --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShardTask(CorpusShard):
    """One shard of one split's episodes (each a trajectory of its own: rollouts differ per instruction)."""

    trajectories: tuple[Trajectory, ...]
    cfg: DaggerConfig
    ccfg: ConvertConfig
    """The source corpus's convert config (dataset, simulator, grids, stored prompt layout)."""
    color_rules: dict[str, Any] | None
    job_hash: str
    checkpoint_sha256: str
    threads: int = 0

    @property
    def size(self) -> int:
        return len(self.trajectories)


def samples_schema(ccfg: ConvertConfig) -> pa.Schema:
    """The source format's samples schema plus the provenance columns."""
    base = convert_samples_schema(ccfg)
    meta = {**(base.metadata or {}), b"solnav.stage": STAGE.encode()}
    return pa.schema([*base, *PROVENANCE], metadata=meta)


def _provenance(task: ShardTask, out: Rollout, table: pa.Table, traj: Trajectory) -> pa.Table:
    """The sample ids of the round (unique beside the source corpus's) and the provenance columns."""
    n = table.num_rows
    ids = [f"{traj.frames_key}/{t}" for t in range(n)]
    table = table.set_column(0, "sample_id", pa.array(ids, pa.string()))
    values = [
        [task.cfg.round] * n,
        [task.cfg.beta_value] * n,
        out.actors,
        out.waypoints,
        [task.checkpoint_sha256] * n,
    ]
    for f, v in zip(PROVENANCE, values, strict=True):
        table = table.append_column(f, pa.array(v).cast(f.type))
    return table


def _color_table(rules: dict[str, Any] | None) -> Any:
    if rules is None:
        return None
    from solnav.pipeline.obs.colors import color_table_from_dict

    return color_table_from_dict(rules, "dagger colour table")


def collect_shard(task: ShardTask, tick: Any) -> dict[str, Any]:
    """Roll out one shard's episodes; publish the kept ones' frames + samples, then the record."""
    cfg, ccfg = task.cfg, task.ccfg
    policy = cached_policy(cfg.checkpoint, task.threads) if cfg.beta_value < 1 else None
    table = _color_table(task.color_rules)
    accounting: list[dict[str, Any]] = []
    timing: Counter[str] = Counter()
    frames = 0
    with CorpusWriter(task.out, task.shard_id, task.job_hash, cfg.parquet) as unit:
        fw = unit.open(task.path(FRAMES), frames_schema(ccfg.resolutions))
        sw = unit.open(task.path(SAMPLES), samples_schema(ccfg))
        for traj in task.trajectories:
            ep = traj.episodes[0]
            entry = {"split": ep.split, "episode_id": ep.episode_id}
            try:
                sim = scene_simulator(ccfg.sim, traj.scene_path)
                out = rollout(sim, ep, policy, cfg, ccfg, table)
                outcome = episode_outcome(sim, out)
            except SetupError:
                raise
            except PipelineError as exc:  # the episode's own fault (a start off the map): recorded
                accounting.append(
                    {**entry, "status": "skipped", "reason": "episode_error", "detail": str(exc)}
                )
                tick(1)
                continue
            timing["rollout_s"] += out.replay.timing["rollout_s"]
            why = keep_reason(cfg, outcome)
            if why is None:
                fw.write(frames_table(traj, out.replay, ccfg, fw.schema))
                samples, _ = samples_table(traj, out.replay, ccfg, out.labels)
                sw.write(_provenance(task, out, samples, traj).cast(sw.schema))
                frames += len(out.replay.frames)
            status = {"status": "collected", "frames_key": traj.frames_key} if why is None else {
                "status": "skipped", "reason": why, "detail": "keep-filter"
            }  # fmt: skip
            accounting.append({**entry, **status, **outcome})
            tick(1)
        infos = unit.close()
    unit.record({"frames": frames, "samples": infos[1].rows, "episodes": accounting})
    return {"shard": task.shard_id, "frames": frames, "samples": infos[1].rows, "timing": dict(timing)}
