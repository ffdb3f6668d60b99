"""The closed loop of one episode: observe, prompt, predict a chunk, execute it with a strategy.

Observation and prompt go through the same functions as convert (``Simulator.render`` in the configured
render mode -> :func:`pipeline.obs.grids.extract_grids` -> :func:`pipeline.obs.prompt.render_prompt` over
the frames :func:`pipeline.obs.prompt.frame_steps` names), so the prompt at step t of a pose sequence is
the text training saw at step t of the same poses.

Strategies (``first``, ``chunk``, ``chain``: which action of the predicted chunks runs) are
:mod:`solnav.pipeline.policy.strategy`'s, shared with DAgger's collection.

An episode ends at STOP (counted as a step) or after ``max_steps`` actions (a timeout, never a success).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from solnav.eval.agents import Agent
from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import CHUNK_SIZE, Action, to_action
from solnav.pipeline.obs.colors import ColorTable
from solnav.pipeline.obs.grids import Frame, extract_grids
from solnav.pipeline.obs.prompt import (
    PromptConfig,
    frame_steps,
    previous_actions,
    prompt_inputs,
    render_inputs,
)
from solnav.pipeline.policy.strategy import STRATEGIES, ChunkExecutor, Strategy
from solnav.pipeline.sim.base import Pose, Simulator


@dataclass
class EpisodeTrace:
    """What happened in one episode. ``positions``/``headings`` hold p_0..p_T (one per executed action,
    STOP included), ``actions`` the T executed SOL-Nav ids."""

    positions: list[list[float]]
    headings: list[float]
    actions: list[int]
    stop_called: bool
    collisions: int
    queries: int
    timings: dict[str, list[float]] = field(default_factory=dict)
    """Seconds per step: ``render`` (simulator RGB / depth / semantic), ``sop`` (grid extraction +
    prompt), ``model`` (policy forward)."""
    frames: list[Frame] | None = None
    prompts: list[str] | None = None
    """Only with ``record=True``: every step's frame, and every step's prompt (also for steps where the
    strategy did not query the policy)."""


@dataclass
class _Observer:
    """One episode's observations: every step's grids (the prompt's history reads earlier ones) and, when
    asked, the step's prompt as the agent is shown it."""

    sim: Simulator
    episode: Episode
    agent: Agent
    prompt_cfg: PromptConfig
    resolutions: Sequence[int]
    color_table: ColorTable | None
    record: bool
    frames: list[Frame] = field(default_factory=list)

    def observe(self, t: int, trace: EpisodeTrace, prompt_needed: bool) -> str | None:
        """Render step ``t``, extract its grids and (``prompt_needed``) its prompt; timed into ``trace``."""
        cfg = self.prompt_cfg
        t0 = time.perf_counter()
        obs = self.sim.render()
        t1 = time.perf_counter()
        self.frames.append(
            extract_grids(
                obs.rgb, obs.depth, obs.semantic, obs.semantic_table, self.resolutions, self.color_table
            )
        )
        prompt = None
        if prompt_needed:
            inputs = prompt_inputs(
                [self.frames[s] for s in frame_steps(t, cfg)],
                self.episode.instruction,
                cfg,
                previous_actions(trace.actions, t, cfg),
            )
            shown = getattr(self.agent, "observe", None)  # an ablated checkpoint replaces a part
            prompt = render_inputs(shown(inputs) if shown else inputs, cfg)
        trace.timings["render"].append(t1 - t0)
        trace.timings["sop"].append(time.perf_counter() - t1)
        if self.record:
            trace.frames.append(self.frames[-1])  # type: ignore[union-attr]
            trace.prompts.append(prompt)  # type: ignore[union-attr, arg-type]
        return prompt


def _query(agent: Agent, t: int, prompt: str | None, trace: EpisodeTrace) -> list[int]:
    """The agent's chunk for step ``t`` (SOL-Nav ids), timed into ``trace``."""
    t0 = time.perf_counter()
    chunk = [int(to_action(a, k)) for k, a in enumerate(agent.predict(t, prompt))]
    trace.timings["model"].append(time.perf_counter() - t0)
    trace.queries += 1
    if len(chunk) < 2:
        raise PipelineError(f"policy {agent.name}: expected a chunk of {CHUNK_SIZE} actions, got {chunk}")
    return chunk


def run_episode(
    sim: Simulator,
    episode: Episode,
    agent: Agent,
    prompt_cfg: PromptConfig,
    *,
    strategy: Strategy = "first",
    max_steps: int = 500,
    resolutions: Sequence[int] = (6, 4, 2),
    color_table: ColorTable | None = None,
    record: bool = False,
) -> EpisodeTrace:
    """Drive ``agent`` through ``episode`` in ``sim`` (the episode's scene already open)."""
    if strategy not in STRATEGIES:
        raise PipelineError(f"eval.strategy: expected one of {', '.join(STRATEGIES)}, got {strategy!r}")
    if max_steps < 1:
        raise PipelineError(f"eval.max_steps: expected >= 1, got {max_steps}")
    sim.set_pose(Pose(np.asarray(episode.start_position, dtype=np.float64), float(episode.start_yaw)))
    observe = agent.needs_prompt or record
    agent.reset(episode)
    pose = sim.get_pose()
    trace = EpisodeTrace(
        positions=[[float(v) for v in pose.position]],
        headings=[float(pose.yaw)],
        actions=[],
        stop_called=False,
        collisions=0,
        queries=0,
        timings={"render": [], "sop": [], "model": []},
        frames=[] if record else None,
        prompts=[] if record else None,
    )
    observer = _Observer(sim, episode, agent, prompt_cfg, resolutions, color_table, record)
    executor = ChunkExecutor(strategy)
    for t in range(max_steps):
        query = executor.wants_query
        prompt = observer.observe(t, trace, query or record) if observe else None
        action = executor.action(_query(agent, t, prompt, trace) if query else None)
        trace.actions.append(action)
        if action == Action.STOP:
            trace.stop_called = True
        elif sim.step(Action(action)):
            trace.collisions += 1
        pose = sim.get_pose()
        trace.positions.append([float(v) for v in pose.position])
        trace.headings.append(float(pose.yaw))
        if trace.stop_called:
            break
    return trace


def goal_distances(
    sim: Simulator, positions: Sequence[Sequence[float]], goal: Sequence[float]
) -> list[float]:
    """Geodesic distance to the goal of every position; consecutive repeats (turns) are asked once."""
    g = np.asarray(goal, dtype=np.float64)
    out: list[float] = []
    last: Sequence[float] | None = None
    for p in positions:
        if last is None or list(p) != list(last):
            d = float(sim.geodesic_distance(np.asarray(p, dtype=np.float64), g))
            last = p
        out.append(d)
    return out


def median_timings(timings: dict[str, list[float]]) -> dict[str, Any]:
    """Median seconds per step of each timed part (``None`` for a part that never ran)."""
    return {k: (float(np.median(v)) if v else None) for k, v in timings.items()}
