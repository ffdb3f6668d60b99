"""Shared fixtures: a small synthetic demo dataset and its conversion, built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO_MANIFEST = REPO / "manifests" / "demo.toml"


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small demo (R2R-CE format) written by ``pipeline demo``'s generator."""
    from solnav.pipeline.demo.generate import generate

    root = tmp_path_factory.mktemp("demo")
    generate(root, scenes=3, episodes_per_scene=4, seed=0, fmt="r2r", progress=False)
    return root


def demo_overrides(demo_root: Path, out: Path) -> list[str]:
    """``--set`` overrides pointing the demo manifest's convert table at a test's own dirs."""
    return [
        f'convert.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'convert.scenes="{demo_root / "scene_datasets"}"',
        f'convert.out="{out}"',
    ]


@pytest.fixture(scope="session")
def demo_convert(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo converted with the manifest's settings (mesh backend, sparse mode): an output dir."""
    from solnav.pipeline.config import load_stage_config
    from solnav.stages.convert import ConvertConfig, run

    out = tmp_path_factory.mktemp("convert")
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(demo_root, out))
    run(cfg, progress=False)
    return out


@pytest.fixture(scope="session")
def demo_checkpoint(demo_convert: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random BERT policy trained for a few steps on the demo conversion (a real train output)."""
    from solnav.train.run import TrainConfig, run

    from train_support import TRAINED_PROMPT, tiny_bert

    bert = tiny_bert(tmp_path_factory.mktemp("bert"))
    out = tmp_path_factory.mktemp("train") / "out"
    cfg = TrainConfig(
        data=[demo_convert],
        out=out,
        model=str(bert),
        pooling="mean",
        head="mlp",
        max_length=256,
        batch_size=8,
        eval_batch_size=16,
        max_steps=6,
        eval_steps=6,
        logging_steps=3,
        eval_splits=["val_seen"],
        prompt=TRAINED_PROMPT,
        length_stats_samples=16,
        max_train_samples=48,
        max_eval_samples=16,
    )
    run(cfg, progress=False)
    return out
