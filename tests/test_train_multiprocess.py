"""Two processes on a CPU (``accelerate launch --num_processes 2``, gloo): one checkpoint, written by rank 0
only, scoring as the single-process run does; the out-dir lock refuses every rank of a second run."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.lock import out_dir_lock

from train_support import tiny_bert, write_corpus

pytestmark = pytest.mark.slow

TABLE = """[train]
data = ["{corpus}"]
out = "{out}"
model = "{model}"
pooling = "mean"
head = "linear"
head_dropout = 0.0
class_weights = "none"
max_length = 128
batch_size = {batch}
eval_batch_size = 8
learning_rate = 1e-3
max_steps = 12
eval_steps = 12
logging_steps = 4
eval_splits = ["val_seen"]
length_stats_samples = 8
seed = {seed}

[train.lora]
dropout = 0.0
"""
"""No dropout (the test's BERT has none either) and an unweighted loss, so that what differs between the
runs is the multi-process arithmetic, not noise the configuration adds."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _train(
    tmp: Path, name: str, processes: int, batch: int, model: Path, corpus: Path, seed: int = 0
) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp / name
    manifest = tmp / f"{name}.toml"
    table = TABLE.format(corpus=corpus, out=out, model=model, batch=batch, seed=seed)
    manifest.write_text(table, encoding="utf-8")
    cmd = [sys.executable, "-m", "solnav.cli", "run", "train", str(manifest), "--json"]
    if processes > 1:
        launch = ["-m", "accelerate.commands.launch", "--cpu", "--num_processes", str(processes)]
        launch += ["--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"]
        launch += ["--main_process_port", str(_free_port())]
        cmd = [sys.executable, *launch, *cmd[1:]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    return out, subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    bert = tiny_bert(
        tmp_path_factory.mktemp("bert"), hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0
    )
    return bert, write_corpus(tmp_path_factory.mktemp("corpus"))


def _probs(run: Path, corpus: Path) -> np.ndarray:
    """The checkpoint's teacher-forced probabilities on every val_seen sample."""
    from solnav.pipeline.corpus import Corpus
    from solnav.pipeline.policy.checkpoint import Policy

    reader = Corpus.open(corpus)
    policy = Policy.from_pretrained(run)
    return policy.predict(policy.prompts_for(reader, reader.samples("val_seen")))[1]


def test_two_processes_give_the_single_process_checkpoint(inputs, tmp_path: Path) -> None:
    """12 steps of 4 samples (4 on one process, 2 + 2 on two): one checkpoint, written by rank 0, whose
    teacher-forced probabilities are at least as close to the single-process run's as a single-process
    run with another seed is. That is the tolerance: the two runs are not bit-equal (each process draws
    its own random state; the gradient is an average of two half-batch means), so "close" is measured
    against the run-to-run variation training has anyway."""
    model, corpus = inputs
    one, r1 = _train(tmp_path, "one", 1, 4, model, corpus)
    two, r2 = _train(tmp_path, "two", 2, 2, model, corpus)
    other, r3 = _train(tmp_path, "seed1", 1, 4, model, corpus, seed=1)
    for r in (r1, r2, r3):
        assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((two / "metrics.json").read_text())["summary"]["steps"] == 12
    assert (two / "adapter_model.safetensors").is_file() and not list(two.rglob("*.tmp*"))
    p1, p2, p3 = (_probs(d, corpus) for d in (one, two, other))
    two_vs_one, seed_vs_one = float(np.abs(p2 - p1).mean()), float(np.abs(p3 - p1).mean())
    print(f"mean |dp|: two processes {two_vs_one:.4f}, another seed {seed_vs_one:.4f}")
    assert two_vs_one <= seed_vs_one
    agree = (p2.argmax(-1) == p1.argmax(-1)).mean()
    assert agree >= (p3.argmax(-1) == p1.argmax(-1)).mean()


def test_a_held_lock_stops_every_rank(inputs, tmp_path: Path) -> None:
    """While another run holds the out dir, both ranks of a two-process run stop at once with its
    message (rank 1 does not wait for a rank 0 that has gone)."""
    model, corpus = inputs
    with out_dir_lock(tmp_path / "held"):
        out, res = _train(tmp_path, "held", 2, 2, model, corpus)
    assert res.returncode != 0
    assert res.stderr.count("another run holds") >= 2, res.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == [".lock"]
