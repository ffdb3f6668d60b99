"""The DAgger benchmark's table: ``pipeline rounds`` run once per training seed (scripts/dagger_bench.sh),
merged. Per seed and round the closed loop with its 95% intervals next to the ``stop`` and ``random``
baselines on the same episodes; per round the mean over seeds; and round k minus round 0 in SR per seed
(eval's paired difference: the same episodes, with a paired bootstrap interval)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from solnav.eval.metrics import paired_difference
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.jsonio import read_json
from solnav.rounds import READ_PARTS, checkpoint_reads, rounds_table


def _records(eval_dir: Path) -> list[dict[str, Any]]:
    """The checkpoint's evaluated episode records in one round's eval."""
    rows = [read_json(p) for p in sorted((eval_dir / "checkpoint" / "episodes").glob("*.json"))]
    return [r for r in rows if r.get("status") == "ok"]


def _paired_sr(base: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """SR of ``rows`` minus ``base`` on their common episodes (eval's paired difference)."""
    d = paired_difference(rows, base)
    return {"episodes": d["episodes"], "diff": d["success"]["mean"], "ci95": d["success"]["ci95"]}


def bench_dagger(root: Path) -> dict[str, Any]:
    """Merge ``root/seed-*/rounds.json`` into one result with its markdown table."""
    runs = sorted(Path(root).glob("seed-*/rounds.json"))
    if not runs:
        raise PipelineError(f"{root}: no seed-*/rounds.json (run scripts/dagger_bench.sh first)")
    seeds: dict[str, Any] = {}
    text = []
    for path in runs:
        doc = read_json(path)
        for r in doc["rounds"]:  # each checkpoint's own report (rows written before it had every part)
            r["reads"] = checkpoint_reads(Path(r["checkpoint"]), doc["split"]) or r.get("reads")
        name = path.parent.name
        base = _records(path.parent / "round-0" / "eval")
        paired = {
            r["round"]: _paired_sr(base, _records(path.parent / f"round-{r['round']}" / "eval"))
            for r in doc["rounds"][1:]
        }
        seeds[name] = {"rounds": doc["rounds"], "sr_vs_round0": paired}
        title = f"### {name} ({doc['split']}, strategy {doc['strategy']})"
        text.append(f"{title}\n\n{rounds_table(doc['rounds'])}")
        for k, p in paired.items():
            if p["episodes"] and p["ci95"]:
                lo, hi = p["ci95"]
                text.append(
                    f"round {k} minus round 0, SR on the same {p['episodes']} episodes: "
                    f"{100 * p['diff']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]\n"
                )
    means = _means(seeds)
    text.append(_means_table(means))
    return {"root": str(root), "seeds": seeds, "means": means, "table": "\n".join(text)}


def _means(seeds: dict[str, Any]) -> list[dict[str, Any]]:
    """Per round, the mean over seeds of the checkpoint's SR, SPL, NE, STOP rate and step-0 accuracies."""
    by_round: dict[int, list[dict[str, Any]]] = {}
    for s in seeds.values():
        for r in s["rounds"]:
            by_round.setdefault(r["round"], []).append(r)
    out = []
    for k, rows in sorted(by_round.items()):
        cps = [r["eval"].get("checkpoint", {}) for r in rows]
        reads = [r.get("reads") or {} for r in rows]

        def mean(values: list[Any]) -> float | None:
            vals = [v for v in values if v is not None]
            return float(np.mean(vals)) if vals else None

        out.append(
            {
                "round": k,
                "seeds": len(rows),
                **{m: mean([c.get(m) for c in cps]) for m in ("success", "spl", "ne", "stop_rate")},
                **{k: mean([r.get(k) for r in reads]) for k in ("step0_intact", *_SWAPPED)},
            }
        )
    return out


_SWAPPED = tuple(f"step0_{p}_swapped" for p in READ_PARTS)


def _means_table(means: list[dict[str, Any]]) -> str:
    def f(v: float | None, scale: float = 100.0, digits: int = 1) -> str:
        return "-" if v is None else f"{scale * v:.{digits}f}"

    lines = [
        "### mean over seeds\n",
        "| round | seeds | SR % | SPL % | NE m | STOP % | step-0 acc | grids swapped | instruction swapped | "
        "prev. actions swapped |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in means:
        lines.append(
            f"| {m['round']} | {m['seeds']} | {f(m['success'])} | {f(m['spl'])} | {f(m['ne'], 1, 2)} | "
            f"{f(m['stop_rate'])} | " + " | ".join(f(m[k], 1, 3) for k in ("step0_intact", *_SWAPPED)) + " |"
        )
    return "\n".join(lines) + "\n"
