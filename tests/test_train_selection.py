"""Checkpoint selection on held-out episodes: deterministic, disjoint from what is reported or trained on,
named in metrics.json and the model card; selecting on a reported split is warned about."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from solnav.pipeline.config import load_stage_config
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.train.config import SelectionSettings, TrainConfig
from solnav.train.data import held_out_keys, load_samples
from solnav.train.run import _selection, run

from train_support import tiny_bert, write_corpus

MANIFESTS = Path(__file__).resolve().parent.parent / "manifests"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_corpus(tmp_path_factory.mktemp("corpus"), {"train": 6, "val_seen": 5, "val_unseen": 2})


def _keys(ds) -> set[str]:
    return set(ds.data.column("frames_key").to_pylist())


def test_held_out_keys_are_deterministic_and_sized():
    keys = [f"val_seen/{i}" for i in range(40)]
    a = held_out_keys(keys, 0.25, "where")
    assert len(a) == 10 and a == held_out_keys(list(reversed(keys)) * 3, 0.25, "where")
    assert len(held_out_keys(keys, 7, "where")) == 7
    assert held_out_keys(keys[:20], 0.25, "where") != a  # by key hash, not by position
    for bad in (40, 0.001, 2.5):
        with pytest.raises(PipelineError, match="where"):
            held_out_keys(keys, bad, "where")


def test_held_out_episodes_leave_the_reported_split(corpus):
    corpora = [Corpus.open(corpus)]
    cfg = TrainConfig(
        data=[corpus], eval_splits=["val_unseen", "val_seen"], selection=SelectionSettings("val_seen", 2)
    )
    evals = {s: load_samples(corpora, s) for s in cfg.eval_splits}
    whole = _keys(evals["val_seen"])
    train, chosen, record = _selection(cfg, corpora, load_samples(corpora, "train"), evals, Path())
    assert len(_keys(chosen)) == 2 and record["episodes"] == 2 and record["of_episodes"] == 5
    assert (
        _keys(chosen).isdisjoint(_keys(evals["val_seen"]))
        and _keys(chosen) | _keys(evals["val_seen"]) == whole
    )
    assert record["held_out"] == sorted(_keys(chosen)) and not record["warnings"]
    assert not record["reported_includes_selection"] and len(_keys(train)) == 6
    # eval leaves these episodes out of its numbers on val_seen (eval.run.selection_holdout)
    assert record["held_out_episodes"] == sorted(set(chosen.data.column("episode_id").to_pylist()))
    assert set(record["held_out_episodes"]).isdisjoint(
        evals["val_seen"].data.column("episode_id").to_pylist()
    )


def test_selection_on_the_training_split_holds_episodes_out_of_training(corpus):
    corpora = [Corpus.open(corpus)]
    cfg = TrainConfig(data=[corpus], eval_splits=["val_seen"], selection=SelectionSettings("train", 0.5))
    evals = {"val_seen": load_samples(corpora, "val_seen")}
    train, chosen, record = _selection(cfg, corpora, load_samples(corpora, "train"), evals, Path())
    assert len(_keys(train)) == 3 and _keys(train).isdisjoint(_keys(chosen)) and not record["warnings"]


def test_selecting_on_a_reported_split_is_warned(corpus):
    corpora = [Corpus.open(corpus)]
    cfg = TrainConfig(data=[corpus], eval_splits=["val_seen"])
    evals = {"val_seen": load_samples(corpora, "val_seen")}
    _, chosen, record = _selection(cfg, corpora, load_samples(corpora, "train"), evals, Path())
    assert record["split"] == "val_seen" and record["reported_includes_selection"]
    assert len(chosen) == len(evals["val_seen"]) and "optimistic" in record["warnings"][0]


@pytest.mark.parametrize("name", ["r2r_ce", "rxr_ce", "demo"])
def test_shipped_manifests_select_on_held_out_val_seen(name):
    cfg = load_stage_config(MANIFESTS / f"{name}.toml", "train", TrainConfig)
    assert cfg.selection.split == "val_seen" and cfg.selection.holdout > 0


def test_a_run_names_its_selection_in_metrics_and_card(tmp_path, corpus, caplog):
    bert = tiny_bert(tmp_path / "bert")
    common = dict(
        data=[corpus], model=str(bert), pooling="mean", max_length=128, max_steps=2, eval_steps=2,
        eval_splits=["val_seen", "val_unseen"],
    )  # fmt: skip
    held = TrainConfig(out=tmp_path / "held", selection=SelectionSettings("val_seen", 2), **common)
    summary = run(held, progress=False)
    metrics = json.loads((tmp_path / "held" / "metrics.json").read_text())
    sel = metrics["selection"]
    assert summary["selection_split"] == sel["split"] == "val_seen" and not metrics["warnings"]
    reported = metrics["splits"]["val_seen"]["samples"]
    whole = len(load_samples([Corpus.open(corpus)], "val_seen"))
    assert sel["metrics"]["samples"] == sel["samples"] and reported + sel["samples"] == whole
    card = (tmp_path / "held" / "README.md").read_text()
    assert "2 held-out paths of `val_seen`" in card and "without the held-out episodes" in card
    with caplog.at_level(logging.WARNING, logger="solnav"):
        run(TrainConfig(out=tmp_path / "whole", **common), progress=False)
    metrics = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    assert metrics["warnings"] and metrics["selection"]["reported_includes_selection"]
    assert any("optimistic" in r.getMessage() for r in caplog.records)
