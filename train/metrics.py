"""What HF Trainer reports during training (per-step accuracy, chunk exact match) and the training curves
picture; the full teacher-forced metrics are :mod:`solnav.pipeline.policy.metrics`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def trainer_metrics(eval_pred: Any) -> dict[str, float]:
    """``compute_metrics`` for HF Trainer: per-step accuracy and chunk exact match from logits."""
    logits, labels = eval_pred.predictions, eval_pred.label_ids
    if isinstance(logits, tuple):
        logits = logits[0]
    pred = np.asarray(logits).argmax(-1)
    labels = np.asarray(labels)[:, : pred.shape[1]]  # the chunk's labels (auxiliary targets follow)
    out = {f"step{k}_accuracy": float((pred[:, k] == labels[:, k]).mean()) for k in range(labels.shape[1])}
    out["chunk_exact_match"] = float((pred == labels).all(1).mean())
    return out


def plot_curves(log_history: list[dict[str, Any]], path: Path, baseline: float | None = None) -> Path:
    """Loss (train, validation) and validation step-0 accuracy / chunk exact match against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [(e["step"], e["loss"]) for e in log_history if "loss" in e and "step" in e]
    evals = [e for e in log_history if "eval_loss" in e]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    if train:
        ax1.plot(*zip(*train, strict=True), label="train loss")
    if evals:
        ax1.plot([e["step"] for e in evals], [e["eval_loss"] for e in evals], "o-", label="validation loss")
        ax2.plot(
            [e["step"] for e in evals],
            [e.get("eval_step0_accuracy") for e in evals],
            "o-",
            label="step-0 acc",
        )
        ax2.plot(
            [e["step"] for e in evals],
            [e.get("eval_chunk_exact_match") for e in evals],
            "s-",
            label="chunk exact",
        )
    if baseline is not None:
        ax2.axhline(baseline, color="gray", linestyle="--", label="majority step-0")
    ax1.set(xlabel="step", ylabel="loss", title="loss")
    ax2.set(xlabel="step", ylabel="accuracy", title="validation", ylim=(0, 1))
    for ax in (ax1, ax2):
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
