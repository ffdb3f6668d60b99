"""Teacher-forced chunk metrics, the one scorer's numbers (:meth:`Policy.score`, train's metrics.json,
eval's offline block, ``pipeline score``).

All metrics are over action chunks: ``pred`` and ``labels`` are (N, steps) SOL-Nav ids. Precision / recall
/ confusion are given for step 0 (the action executed first) and for all steps pooled. The majority-class
baseline predicts, per step, the most frequent training label; its chunk is those per-step majorities.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import ACTION_NAMES, NUM_ACTIONS


def confusion(pred: np.ndarray, labels: np.ndarray, classes: int = NUM_ACTIONS) -> np.ndarray:
    """``m[true, predicted]`` counts."""
    m = np.zeros((classes, classes), dtype=np.int64)
    np.add.at(m, (labels.reshape(-1), pred.reshape(-1)), 1)
    return m


def per_class(m: np.ndarray) -> dict[str, dict[str, float | int]]:
    """Precision, recall and support per class from a confusion matrix (0 where undefined)."""
    out = {}
    for c, name in enumerate(ACTION_NAMES[: m.shape[0]]):
        tp, predicted, support = int(m[c, c]), int(m[:, c].sum()), int(m[c, :].sum())
        out[name] = {
            "precision": round(tp / predicted, 4) if predicted else 0.0,
            "recall": round(tp / support, 4) if support else 0.0,
            "support": support,
        }
    return out


def majority_classes(train_labels: np.ndarray) -> list[int]:
    """Most frequent training label of each chunk step (ties to the lower id)."""
    return [
        int(np.bincount(train_labels[:, k], minlength=NUM_ACTIONS).argmax())
        for k in range(train_labels.shape[1])
    ]


def chunk_metrics(
    pred: np.ndarray, labels: np.ndarray, majority: list[int] | None = None, steps: np.ndarray | None = None
) -> dict[str, Any]:
    """Per-step accuracy, chunk exact match, per-class precision / recall, confusion, majority baseline;
    with ``steps`` (each sample's step in its episode), ``first_step_accuracy``: step-0 accuracy on the
    samples at the start of an episode (None without any)."""
    pred, labels = np.asarray(pred), np.asarray(labels)
    if pred.shape != labels.shape or pred.ndim != 2:
        raise PipelineError(
            f"scores: predicted chunks {pred.shape} do not match the label chunks {labels.shape}"
        )
    width = labels.shape[1]
    out: dict[str, Any] = {"samples": int(labels.shape[0])}
    for k in range(width):
        out[f"step{k}_accuracy"] = (
            round(float((pred[:, k] == labels[:, k]).mean()), 4) if len(labels) else 0.0
        )
    out["mean_step_accuracy"] = round(float((pred == labels).mean()), 4) if len(labels) else 0.0
    out["chunk_exact_match"] = round(float((pred == labels).all(1).mean()), 4) if len(labels) else 0.0
    if steps is not None:
        first = np.asarray(steps) == 0
        out["first_step_accuracy"] = (
            round(float((pred[first, 0] == labels[first, 0]).mean()), 4) if first.any() else None
        )
    m0, mall = confusion(pred[:, 0], labels[:, 0]), confusion(pred, labels)
    out["per_class_step0"] = per_class(m0)
    out["per_class_all_steps"] = per_class(mall)
    out["confusion_step0"] = m0.tolist()
    out["confusion_all_steps"] = mall.tolist()
    if majority is not None:
        base = np.broadcast_to(np.asarray(majority), labels.shape)
        out["majority_baseline"] = {
            "classes": [ACTION_NAMES[c] for c in majority],
            **{
                f"step{k}_accuracy": round(float((base[:, k] == labels[:, k]).mean()), 4)
                for k in range(width)
            },
            "chunk_exact_match": round(float((base == labels).all(1).mean()), 4),
        }
    return out
