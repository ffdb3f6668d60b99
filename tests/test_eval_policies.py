"""Baseline policies, the prompt-config check, offline accuracy arithmetic (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from solnav.eval.agents import ForwardAgent, OracleAgent, RandomAgent, make_agent
from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.policy.metrics import chunk_metrics


def episode(eid: str = "1", actions: tuple[int, ...] | None = (3, 3, 1, 3, 0)) -> Episode:
    return Episode(
        dataset="r2r",
        split="val_unseen",
        episode_id=eid,
        trajectory_id=eid,
        scene="s",
        scene_path=Path("s.glb"),
        start_position=(0.0, 0.0, 0.0),
        start_yaw=0.0,
        goals=((1.0, 0.0, 0.0),),
        goal_radius=3.0,
        geodesic_distance=None,
        reference_path=((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)),
        instruction="go",
        instruction_id=eid,
        language="en-US",
        role="",
        gt_actions=actions,
        gt_locations=None,
        source="x",
    )


def test_oracle_chunks_are_the_training_targets() -> None:
    p = OracleAgent()
    p.reset(episode())
    assert p.predict(0, None) == [3, 3, 1, 3]
    assert p.predict(3, None) == [3, 0, 0, 0]
    assert p.predict(9, None) == [0, 0, 0, 0]
    with pytest.raises(PipelineError, match="needs gt actions"):
        p.reset(episode(actions=None))


def test_forward_walks_then_stops() -> None:
    p = ForwardAgent(steps=2)
    assert [p.predict(t, None)[0] for t in range(4)] == [3, 3, 0, 0]


def test_random_is_seeded_per_episode_and_follows_its_distribution() -> None:
    a, b = RandomAgent(seed=7), RandomAgent(seed=7)
    a.reset(episode("1"))
    first = [a.predict(t, None) for t in range(5)]
    a.reset(episode("2"))
    a.predict(0, None)
    b.reset(episode("1"))  # a fresh worker, another order: the same actions for episode 1
    assert [b.predict(t, None) for t in range(5)] == first
    a.reset(episode("3"))
    draws = np.array([a.predict(t, None) for t in range(2000)]).ravel()
    assert abs(np.mean(draws == 3) - 0.68) < 0.03 and abs(np.mean(draws == 0) - 0.02) < 0.01


def test_make_agent_names_problems() -> None:
    with pytest.raises(PipelineError, match="eval.checkpoint: required"):
        make_agent("checkpoint", checkpoint=None, seed=0, forward_steps=1, random_probs=(1, 1, 1, 1))
    with pytest.raises(PipelineError, match="unknown policy"):
        make_agent("smart", checkpoint=None, seed=0, forward_steps=1, random_probs=(1, 1, 1, 1))
    with pytest.raises(PipelineError, match="not found"):
        make_agent(
            "checkpoint", checkpoint=Path("/nonexistent/ckpt"), seed=0, forward_steps=1, random_probs=()
        )
    with pytest.raises(PipelineError, match="random_probs"):
        RandomAgent(0, (1.0, 2.0))


def test_offline_accuracy_by_hand() -> None:
    gt = np.array([[3, 3, 1, 0], [1, 3, 0, 0], [0, 0, 0, 0], [3, 2, 2, 3]])
    pred = np.array([[3, 3, 1, 0], [2, 3, 0, 0], [0, 0, 0, 0], [3, 2, 3, 3]])
    r = chunk_metrics(pred, gt, steps=np.array([0, 5, 9, 0]))
    assert r["step0_accuracy"] == 0.75
    assert [r[f"step{k}_accuracy"] for k in range(4)] == [0.75, 1.0, 0.75, 1.0]
    assert r["chunk_exact_match"] == 0.5
    assert r["first_step_accuracy"] == 1.0
    recall = {name: c["recall"] for name, c in r["per_class_step0"].items()}
    assert recall["turn_left"] == 0.0 and recall["move_forward"] == 1.0
    assert r["per_class_step0"]["turn_right"]["support"] == 0  # no gt turn_right: recall undefined
    assert r["confusion_step0"][1][2] == 1
    with pytest.raises(PipelineError, match="do not match"):
        chunk_metrics(pred[:2], gt, steps=np.zeros(4))
