"""What a policy reads: its teacher-forced score with one part of every prompt taken from another sample.

A model that ignores a part scores the same without it; one that reads it drops. For every part the
prompt module names for the policy's layout (:func:`~solnav.pipeline.obs.prompt.prompt_parts`: the grids,
each frame group's grids, each field, the instruction, the previous actions), the sampled rows are scored
with that part replaced by the same part of a donor: another sample of the split, from another
trajectory, drawn with ``seed``. The grids are also scored blanked (no depth, every label masked). The
replacement happens on the prompt's inputs, before rendering, so it holds for every prompt style.
"""

from __future__ import annotations

from collections.abc import Sequence, Set
from typing import TYPE_CHECKING, Any

import numpy as np

from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptInputs, prompt_parts, render_inputs, replace_part

if TYPE_CHECKING:
    from solnav.pipeline.policy.checkpoint import Policy

READ_COLUMNS = ["sample_id", "split", "instruction", "step", "actions", "frames_key", "frame_steps"]


def sample_rows(
    corpus: Corpus, split: str, limit: int, seed: int, exclude: Set[str] = frozenset()
) -> list[dict[str, Any]]:
    """``limit`` rows of a split drawn with ``seed`` (all when ``limit`` is 0 or covers the split), in
    file order, without the trajectories in ``exclude`` (those that selected the checkpoint); a seeded
    draw, not the first rows, which would all be one trajectory's."""
    columns = READ_COLUMNS + (["noise", "noise_seed"] if corpus.has_columns(split, ["noise"]) else [])
    rows = [r for r in corpus.samples(split, columns) if r["frames_key"] not in exclude]
    if not rows:
        raise PipelineError(f"{corpus.root}/samples: split {split!r} has no samples to score")
    if limit and limit < len(rows):
        pick = np.sort(np.random.default_rng(seed).choice(len(rows), limit, replace=False))
        rows = [rows[int(i)] for i in pick]
    return rows


def donors(rows: Sequence[dict[str, Any]], seed: int) -> list[int]:
    """For every row, the index of a row of another trajectory (``frames_key``), drawn with ``seed``;
    a row's own index only when the rows are all one trajectory's."""
    rng = np.random.default_rng([seed, 1])
    keys = np.asarray([r["frames_key"] for r in rows], dtype=object)
    out = []
    for i, key in enumerate(keys):
        other = np.flatnonzero(keys != key)
        out.append(int(other[rng.integers(len(other))]) if len(other) else i)
    return out


def _scores(policy: Policy, prompts: list[str], labels: np.ndarray, batch_size: int) -> dict[str, float]:
    chunks, _ = policy.predict(prompts, batch_size)
    hit = np.asarray(chunks) == labels
    return {
        "step0_accuracy": round(float(hit[:, 0].mean()), 4),
        "chunk_exact_match": round(float(hit.all(1).mean()), 4),
    }


def reading_report(
    policy: Policy,
    corpus: Corpus,
    split: str,
    *,
    limit: int = 400,
    seed: int = 0,
    batch_size: int = 32,
    parts: Sequence[str] | None = None,
    exclude: Set[str] = frozenset(),
) -> dict[str, Any]:
    """Intact and part-replaced step-0 accuracy and chunk exact match of ``policy`` on ``limit`` seeded
    samples of ``split`` (``drop`` = intact minus replaced), with the training labels' majority baseline."""
    from solnav.pipeline.policy.metrics import chunk_metrics

    cfg = policy.prompt_config
    rows = sample_rows(corpus, split, limit, seed, exclude)
    store = corpus.frames(sorted(cfg.resolutions()), [split])
    inputs: list[PromptInputs] = [corpus.inputs(r, cfg, store) for r in rows]
    labels = np.asarray([r["actions"] for r in rows], dtype=np.int64)
    donor = donors(rows, seed)
    chunks, _ = policy.predict([render_inputs(x, cfg) for x in inputs], batch_size)
    intact_full = chunk_metrics(np.asarray(chunks), labels, policy.info.get("majority_classes"))
    intact = {k: intact_full[k] for k in ("step0_accuracy", "chunk_exact_match")}
    wanted = list(parts) if parts is not None else prompt_parts(cfg)
    replaced: dict[str, Any] = {}
    for part in wanted:
        texts = [render_inputs(replace_part(x, part, cfg, inputs[j]), cfg) for x, j in zip(inputs, donor)]
        replaced[part] = _scores(policy, texts, labels, batch_size)
    blank = [render_inputs(replace_part(x, "grids", cfg), cfg) for x in inputs]
    replaced["grids (blank)"] = _scores(policy, blank, labels, batch_size)
    for s in replaced.values():
        s["drop"] = round(intact["step0_accuracy"] - s["step0_accuracy"], 4)
    majority = intact_full.get("majority_baseline", {})
    return {
        "split": split,
        "samples": len(rows),
        "seed": seed,
        "excluded_trajectories": len(exclude),
        "donor": "the same part of a sample of another trajectory of the split, drawn with the seed",
        "intact": intact,
        "majority_step0_accuracy": majority.get("step0_accuracy"),
        "parts": replaced,
    }


def reading_table(report: dict[str, Any]) -> str:
    """The report as a markdown table (intact first, then every replaced part, then the majority)."""
    lines = ["| prompt | step-0 accuracy | drop | chunk exact match |", "| --- | ---: | ---: | ---: |"]
    i = report["intact"]
    lines.append(f"| intact | {i['step0_accuracy']:.3f} | | {i['chunk_exact_match']:.3f} |")
    for part, s in report["parts"].items():
        what = part if part.endswith("(blank)") else f"{part} swapped"
        lines.append(
            f"| {what} | {s['step0_accuracy']:.3f} | {s['drop']:.3f} | {s['chunk_exact_match']:.3f} |"
        )
    if report.get("majority_step0_accuracy") is not None:
        lines.append(f"| majority class | {report['majority_step0_accuracy']:.3f} | | |")
    return "\n".join(lines) + "\n"
