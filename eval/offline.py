"""Offline (teacher-forced) scoring of a checkpoint on samples shards: the reference code's metric.

Each sample is the prompt at step t of a gt trajectory; the model predicts the chunk ``a_t..a_t+3`` and is
compared with the gt chunk. Reported: accuracy of each chunk position (``head_accuracy[k]``; the reference
code's "step-0 action accuracy", 73.15% on R2R-CE val_unseen, is ``head_accuracy[0]``), exact-chunk
accuracy, accuracy on the first step of each episode, per-class recall of the first action and its
confusion matrix.

Prompts follow the corpus reader's one rule (:meth:`solnav.pipeline.corpus.Corpus.prompt`): the ``prompt``
column when the corpus stores what the checkpoint's prompt config renders, otherwise (``prompts="frames"``,
a null ``prompt`` written by ``--no-prompt``, another layout) rendered from the frames shards with the
checkpoint's prompt config and the row's recorded noise. A corpus made with other observation settings
than the checkpoint's spec is refused unless the key is allowed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import ACTION_NAMES, NUM_ACTIONS
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.policy.checkpoint import Policy

PromptSource = Literal["auto", "stored", "frames"]


SAMPLE_COLUMNS = [
    "sample_id", "split", "instruction", "step", "actions", "frames_key", "frame_steps", "prompt",
    "prompt_style",
]  # fmt: skip


def load_samples(
    corpus: Corpus, split: str, prompt_cfg: PromptConfig, prompts: PromptSource = "auto", limit: int = 0
) -> tuple[list[str], np.ndarray, np.ndarray, list[str]]:
    """(prompts, gt chunks (N, 4), steps (N,), sample ids) of a split, validated at the door."""
    columns = SAMPLE_COLUMNS + (["noise", "noise_seed"] if corpus.has_columns(split, ["noise"]) else [])
    rows = corpus.samples(split, columns, limit)
    if not rows:
        raise PipelineError(f"{corpus.root}/samples: split {split!r} has no samples")
    if prompts == "stored":
        bad = next((r for r in rows if r["prompt"] is None or r["prompt_style"] != prompt_cfg.style), None)
        if bad is not None:
            raise PipelineError(
                f"{corpus.root}/samples: sample {bad['sample_id']}: field 'prompt' is null or of style "
                f"{bad['prompt_style']!r}, the checkpoint uses {prompt_cfg.style!r} (use prompts='frames')"
            )
        texts = [r["prompt"] for r in rows]
    else:
        store = corpus.frames(sorted(prompt_cfg.resolutions()), [split])
        texts = [corpus.prompt(r, prompt_cfg, store, render=prompts == "frames") for r in rows]
    chunks = np.asarray([r["actions"] for r in rows], dtype=np.int64)
    steps = np.asarray([r["step"] for r in rows], dtype=np.int64)
    return texts, chunks, steps, [r["sample_id"] for r in rows]


def accuracy_report(pred: np.ndarray, gt: np.ndarray, steps: np.ndarray) -> dict[str, Any]:
    """Teacher-forced accuracies of predicted chunks ``pred`` (N, 4) against ``gt`` (N, 4)."""
    pred = np.asarray(pred, dtype=np.int64)
    gt = np.asarray(gt, dtype=np.int64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise PipelineError(f"offline: predicted chunks {pred.shape} do not match gt chunks {gt.shape}")
    hit = pred == gt
    confusion = np.zeros((NUM_ACTIONS, NUM_ACTIONS), dtype=np.int64)
    np.add.at(confusion, (gt[:, 0], pred[:, 0]), 1)
    recall = {
        ACTION_NAMES[a]: (float(confusion[a, a] / confusion[a].sum()) if confusion[a].sum() else None)
        for a in range(NUM_ACTIONS)
    }
    first = steps == 0
    return {
        "samples": int(len(gt)),
        "step0_accuracy": float(hit[:, 0].mean()),
        "head_accuracy": [float(x) for x in hit.mean(axis=0)],
        "chunk_accuracy": float(hit.all(axis=1).mean()),
        "first_step_accuracy": float(hit[first, 0].mean()) if first.any() else None,
        "recall": recall,
        "confusion": confusion.tolist(),
        "confusion_axes": "rows: gt first action; columns: predicted (stop, left, right, forward)",
    }


def offline_scores(
    predictor: Policy,
    data: Path,
    split: str,
    *,
    prompts: PromptSource = "auto",
    batch_size: int = 8,
    limit: int = 0,
    allow: Sequence[str] = (),
) -> dict[str, Any]:
    """Score ``predictor`` (``.prompt_config``, ``.predict``) on a convert output's samples of ``split``."""
    cfg = predictor.prompt_config
    corpus = Corpus.open(data)
    allowed = predictor.check_corpus(corpus, allow)
    texts, gt, steps, _ = load_samples(corpus, split, cfg, prompts, limit)
    pred = []
    for i in range(0, len(texts), batch_size):
        chunks, _ = predictor.predict(texts[i : i + batch_size])
        pred.append(np.asarray(chunks, dtype=np.int64))
    report = accuracy_report(np.concatenate(pred), gt, steps)
    return {"split": split, "data": str(data), **report, "spec_mismatches_allowed": allowed}
