"""What a policy does, beside how well: its action mix, STOP rate, episodes without motion or stuck in a
long run of one action, and its timeouts (``behaviour`` in every summary, a table in metrics.md)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from solnav.pipeline.obs.actions import ACTION_NAMES

LONG_RUN = 50
"""A run of at least this many identical actions in one episode is reported (a policy stuck turning)."""


def longest_run(actions: Sequence[int]) -> int:
    """Length of the longest run of one repeated action."""
    best = run = 0
    for i, a in enumerate(actions):
        run = run + 1 if i and a == actions[i - 1] else 1
        best = max(best, run)
    return best


def behaviour(rows: Iterable[Mapping[str, Any]], long_run: int = LONG_RUN) -> dict[str, Any]:
    """What a policy does, beside how well: the action histogram over all executed actions, the share of
    episodes that call STOP, episodes that never move (path length 0), episodes with a run of at least
    ``long_run`` identical actions, and the mean number of steps of the episodes that time out."""
    rows = list(rows)
    out: dict[str, Any] = {"episodes": len(rows)}
    if not rows:
        return out
    counts = np.zeros(len(ACTION_NAMES), dtype=np.int64)
    for r in rows:
        counts += np.bincount(np.asarray(r["actions"], dtype=np.int64), minlength=len(ACTION_NAMES))
    total = max(int(counts.sum()), 1)
    timeouts = [r["steps"] for r in rows if not r["stop_called"]]
    out.update(
        actions={name: int(c) for name, c in zip(ACTION_NAMES, counts, strict=True)},
        action_share={name: round(float(c) / total, 4) for name, c in zip(ACTION_NAMES, counts, strict=True)},
        stop_rate=float(np.mean([bool(r["stop_called"]) for r in rows])),
        path_length_zero=int(sum(float(r["path_length"] or 0.0) == 0.0 for r in rows)),
        long_runs=int(sum(longest_run(r["actions"]) >= long_run for r in rows)),
        long_run_threshold=long_run,
        timeouts=len(timeouts),
        timeout_mean_steps=float(np.mean(timeouts)) if timeouts else None,
    )
    return out


def behaviour_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table, one row per policy: STOP rate, episodes without motion or with long runs, the
    action mix and the timeouts."""
    head = f"| policy | STOP called | PL = 0 | run >= {LONG_RUN} | stop / left / right / forward | "
    lines = [head + "timeouts (mean steps) |", "|---|---:|---:|---:|---|---:|"]
    for name, b in summaries.items():
        if not b or not b.get("episodes"):
            continue
        mix = " / ".join(f"{100 * v:.0f}%" for v in b["action_share"].values())
        mean = "-" if b["timeout_mean_steps"] is None else f"{b['timeout_mean_steps']:.0f}"
        lines.append(
            f"| {name} | {100 * b['stop_rate']:.0f}% | {b['path_length_zero']} | {b['long_runs']} | {mix} | "
            f"{b['timeouts']} ({mean}) |"
        )
    return "\n".join(lines) + "\n"
