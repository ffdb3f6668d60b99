"""Agents the closed loop drives, one per ``eval.policies`` entry: a trained checkpoint (the
:class:`~solnav.pipeline.policy.checkpoint.Policy` it loads, with its closed-loop ablations) and four
reference baselines.

Every agent answers a 4-action chunk (SOL-Nav ids) per query; the execution strategy in
:mod:`eval.loop` decides which of those actions run. ``oracle`` replays the gt actions so that, under
every strategy, the executed sequence is exactly the gt one: it checks the harness (simulator, metrics,
strategies), not a model.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import CHUNK_SIZE, NUM_ACTIONS, Action, action_chunk
from solnav.pipeline.obs.prompt import PromptConfig, PromptInputs, replace_part

POLICIES = ("checkpoint", "oracle", "random", "forward", "stop")
ABLATIONS = ("grids_swapped", "grids_blank")
"""Closed-loop variants of the checkpoint (``eval.policies`` entries ``checkpoint:<ablation>``): every
prompt's grids taken from a random sample of the donor corpus's split, or blanked; the previous actions
and the instruction stay the episode's own. A policy that reads its observation loses success."""


def split_policy_name(name: str) -> tuple[str, str | None]:
    """``"checkpoint:grids_swapped"`` -> ``("checkpoint", "grids_swapped")``; a plain name has no
    ablation. Raises naming the known names."""
    base, _, ablation = name.partition(":")
    known = ", ".join([*POLICIES, *(f"checkpoint:{a}" for a in ABLATIONS)])
    if base not in POLICIES or (ablation and (base != "checkpoint" or ablation not in ABLATIONS)):
        raise PipelineError(f"eval.policies: unknown policy {name!r} (known: {known})")
    return base, ablation or None


def policy_dir(name: str) -> str:
    """The output directory of a policy (``checkpoint:grids_swapped`` -> ``checkpoint-grids_swapped``)."""
    return name.replace(":", "-")


RANDOM_PROBS = (0.02, 0.15, 0.15, 0.68)
"""stop / left / right / forward: VLN-CE's RandomAgent (``vlnce_baselines/nonlearning_agents.py``) samples
the R2R-CE train action distribution, 2% stop, 68% forward, 15% each turn."""

FORWARD_STEPS = 37
"""VLN-CE's HandcraftedAgent walks 37 forward steps (the average train trajectory) after a random turn;
``forward`` keeps the start heading, so it is deterministic."""


class Agent(Protocol):
    """What the closed loop drives (:func:`solnav.eval.loop.run_episode`): an episode's reset, then one
    chunk per query."""

    name: str
    needs_prompt: bool
    """Whether :meth:`predict` reads the prompt (the loop skips rendering for policies that do not)."""

    def reset(self, episode: Episode) -> None: ...

    def predict(self, t: int, prompt: str | None) -> list[int]:
        """The chunk for step ``t`` (4 SOL-Nav ids)."""


class OracleAgent:
    """Replays the episode's gt actions: the chunk at step t is ``gt[t:t+4]`` stop-padded."""

    name = "oracle"
    needs_prompt = False

    def __init__(self) -> None:
        self._actions: tuple[int, ...] = ()

    def reset(self, episode: Episode) -> None:
        if not episode.gt_actions:
            raise PipelineError(
                f"episode {episode.episode_id}: the oracle policy needs gt actions (none in the split)"
            )
        self._actions = episode.gt_actions

    def predict(self, t: int, prompt: str | None) -> list[int]:
        if t >= len(self._actions):
            return [int(Action.STOP)] * CHUNK_SIZE
        return action_chunk(self._actions, t)


class RandomAgent:
    """Samples each action from a fixed distribution; seeded per episode so that the result of an
    episode does not depend on which worker ran it or in which order (resume gives the same summary)."""

    name = "random"
    needs_prompt = False

    def __init__(self, seed: int, probs: tuple[float, ...] = RANDOM_PROBS) -> None:
        p = np.asarray(probs, dtype=np.float64)
        if p.shape != (NUM_ACTIONS,) or np.any(p < 0) or p.sum() <= 0:
            raise PipelineError(
                f"eval.random_probs: expected {NUM_ACTIONS} non-negative weights, got {probs!r}"
            )
        self._p = p / p.sum()
        self._seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self, episode: Episode) -> None:
        self._rng = np.random.default_rng([self._seed, zlib.crc32(episode.episode_id.encode())])

    def predict(self, t: int, prompt: str | None) -> list[int]:
        return [int(a) for a in self._rng.choice(NUM_ACTIONS, size=CHUNK_SIZE, p=self._p)]


class ForwardAgent:
    """Moves forward ``steps`` times, then stops."""

    name = "forward"
    needs_prompt = False

    def __init__(self, steps: int = FORWARD_STEPS) -> None:
        if steps < 0:
            raise PipelineError(f"eval.forward_steps: expected >= 0, got {steps}")
        self._seq = [int(Action.MOVE_FORWARD)] * steps + [int(Action.STOP)]

    def reset(self, episode: Episode) -> None:
        return None

    def predict(self, t: int, prompt: str | None) -> list[int]:
        return action_chunk(self._seq, min(t, len(self._seq) - 1))


class StopAgent:
    """Calls STOP at once: the baseline a policy that stays put scores, so a checkpoint's NE is judged
    against not moving at all (random and forward walk away and flatter anything)."""

    name = "stop"
    needs_prompt = False

    def reset(self, episode: Episode) -> None:
        return None

    def predict(self, t: int, prompt: str | None) -> list[int]:
        return [int(Action.STOP)] * CHUNK_SIZE


class CheckpointAgent:
    """A trained model (a train output dir), queried with the prompt of the current step; with an
    ``ablation``, the grids of every prompt are replaced first (:data:`ABLATIONS`)."""

    name = "checkpoint"
    needs_prompt = True

    def __init__(
        self,
        checkpoint: Path,
        ablation: str | None = None,
        donors: Path | None = None,
        split: str = "",
        seed: int = 0,
    ) -> None:
        if not Path(checkpoint).exists():
            raise PipelineError(
                f"eval.checkpoint: {checkpoint}: not found (train first, or point at a train output dir)"
            )
        from solnav.pipeline.policy.checkpoint import Policy

        self.policy = Policy.from_pretrained(checkpoint)
        """The loaded checkpoint."""
        self.checkpoint = Path(checkpoint)
        self.ablation = ablation
        self.name = f"checkpoint:{ablation}" if ablation else "checkpoint"
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._trajectory = ""
        self._donors: Any = None
        if ablation == "grids_swapped":
            self._donors = _Donors(donors, split, self.policy.prompt_config)

    @property
    def prompt_config(self) -> PromptConfig:
        return self.policy.prompt_config

    def reset(self, episode: Episode) -> None:
        self._rng = np.random.default_rng([self._seed, zlib.crc32(episode.episode_id.encode())])
        self._trajectory = episode.trajectory_id

    def observe(self, inputs: PromptInputs) -> PromptInputs:
        """The prompt inputs this policy is shown at a step (the ablation applied)."""
        cfg = self.prompt_config
        if self.ablation == "grids_blank":
            return replace_part(inputs, "grids", cfg)
        if self.ablation == "grids_swapped":
            return replace_part(inputs, "grids", cfg, self._donors.draw(self._rng, self._trajectory))
        return inputs

    def predict(self, t: int, prompt: str | None) -> list[int]:
        if prompt is None:
            raise PipelineError("checkpoint policy: no prompt rendered for this step")
        chunks, _ = self.policy.predict([prompt])
        return [int(a) for a in np.asarray(chunks)[0]]


class _Donors:
    """The samples whose grids a ``grids_swapped`` checkpoint is shown: a corpus split, read once."""

    def __init__(self, root: Path | None, split: str, cfg: PromptConfig) -> None:
        from solnav.pipeline.corpus import Corpus

        if root is None:
            raise PipelineError(
                "eval.policies: 'checkpoint:grids_swapped' needs a corpus to take grids from "
                "(eval.offline or eval.donors)"
            )
        self.corpus = Corpus.open(root)
        columns = ["sample_id", "split", "instruction", "step", "frames_key", "trajectory_id"]
        self.rows = self.corpus.samples(split, columns)
        if not self.rows:
            raise PipelineError(f"{root}/samples: split {split!r} has no samples to take grids from")
        self.cfg = cfg
        self.store = self.corpus.frames(sorted(cfg.resolutions()), [split])

    def draw(self, rng: np.random.Generator, trajectory: str) -> PromptInputs:
        """A random sample's prompt inputs, from another trajectory than the episode's when there is one."""
        for _ in range(16):
            row = self.rows[int(rng.integers(len(self.rows)))]
            if str(row["trajectory_id"]) != str(trajectory):
                break
        return self.corpus.inputs(row, self.cfg, self.store, noise=False)


def make_agent(
    name: str,
    *,
    checkpoint: Path | None,
    seed: int,
    forward_steps: int,
    random_probs: tuple[float, ...],
    donors: Path | None = None,
    split: str = "",
) -> Agent:
    """Build the agent of an ``eval.policies`` entry."""
    base, ablation = split_policy_name(name)
    if base == "oracle":
        return OracleAgent()
    if base == "random":
        return RandomAgent(seed, random_probs)
    if base == "forward":
        return ForwardAgent(forward_steps)
    if base == "stop":
        return StopAgent()
    if checkpoint is None:
        raise PipelineError(f"eval.checkpoint: required for policy {name!r} (a train output dir)")
    return CheckpointAgent(checkpoint, ablation, donors, split, seed)
