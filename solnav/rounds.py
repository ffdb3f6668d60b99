"""``pipeline rounds``: DAgger rounds from one job manifest. Round 0 is ``[dagger] checkpoint`` evaluated
with ``[eval]``; round k collects with round k-1's checkpoint (``[dagger]``, beta = p ** k), trains with
``[train]`` on its ``data`` plus every round collected so far, and evaluates the new checkpoint.

Each step is an ordinary stage output under ``rounds_out/round-{k}/`` (``collect``, ``train``,
``eval``), so a round can be rerun or inspected alone, and a rerun of the whole loop finds every finished
step up to date. ``rounds.json`` and ``rounds.md`` hold the table: per round, what was collected, the
closed loop with its 95% intervals beside the ``stop`` and ``random`` baselines on the same episodes,
and the step-0 accuracy intact and with the grids swapped.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from solnav.eval.config import EvalConfig
from solnav.pipeline.config import apply_overrides, load_manifest, load_stage_config
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.report import console
from solnav.pipeline.shards import write_json_atomic, write_text_atomic
from solnav.stages.dagger import DaggerConfig
from solnav.train.config import TrainConfig

METRICS = ("success", "spl", "ne")
"""The closed-loop metrics of the table (eval's registry names)."""


def _closed_loop(summary: dict[str, Any]) -> dict[str, Any]:
    """Per policy of an eval summary: SR / SPL / NE with their intervals, the STOP rate, episodes."""
    out: dict[str, Any] = {}
    for name, s in summary["policies"].items():
        m = s.get("metrics") or {}
        ci = m.get("ci95") or {}
        out[name] = {
            "episodes": s.get("episodes_evaluated"),
            **{k: m.get(k) for k in METRICS},
            **{f"{k}_ci95": ci.get(k) for k in METRICS},
            "stop_rate": (s.get("behaviour") or {}).get("stop_rate"),
        }
    return out


READ_PARTS = ("grids", "instruction", "prev_actions")
"""The prompt parts whose swap the table shows beside the intact step-0 accuracy."""


def checkpoint_reads(checkpoint: Path, split: str) -> dict[str, Any]:
    """Step-0 accuracy intact and with the grids, the instruction and the previous actions each taken
    from another trajectory's sample, from the checkpoint's reading report (train's metrics.json)."""
    metrics = Path(checkpoint) / "metrics.json"
    reads = (read_json(metrics).get("reads") or {}).get(split) if metrics.is_file() else None
    if not reads:
        return {}
    parts = reads["parts"]
    return {
        "step0_intact": reads["intact"]["step0_accuracy"],
        **{f"step0_{p}_swapped": parts[p]["step0_accuracy"] for p in READ_PARTS if p in parts},
        "reads_samples": reads.get("samples"),
    }


def _evaluate(ecfg: EvalConfig, checkpoint: Path, out: Path, jobs: int, progress: bool) -> dict[str, Any]:
    from solnav.eval.run import run as run_eval

    summary = run_eval(replace(ecfg, checkpoint=checkpoint, out=out), progress=progress, jobs=jobs)
    return _closed_loop(summary)


def run_rounds(
    manifest: Path, overrides: list[str], *, jobs: int = 1, progress: bool = True
) -> dict[str, Any]:
    """Round 0's eval, then ``dagger.rounds`` rounds of collect -> train on the union -> eval."""
    from solnav.stages.dagger import run as run_dagger
    from solnav.train.run import run as run_train

    doc = apply_overrides(load_manifest(manifest), overrides)
    dcfg = load_stage_config(doc, "dagger", DaggerConfig)
    tcfg = load_stage_config(doc, "train", TrainConfig)
    ecfg = load_stage_config(doc, "eval", EvalConfig)
    root = Path(dcfg.rounds_out)
    checkpoint, data = Path(dcfg.checkpoint), list(tcfg.data)
    rows = [{"round": 0, "beta": None, "checkpoint": str(checkpoint), "collected": None}]
    rows[0]["eval"] = _evaluate(ecfg, checkpoint, root / "round-0" / "eval", jobs, progress)
    rows[0]["reads"] = checkpoint_reads(checkpoint, tcfg.eval_splits[0])
    for k in range(1, dcfg.rounds + 1):
        here = root / f"round-{k}"
        if progress:
            console.print(f"[bold]rounds: round {k} of {dcfg.rounds}[/]")
        collected = run_dagger(
            replace(dcfg, round=k, checkpoint=checkpoint, out=here / "collect"), progress=progress, jobs=jobs
        )
        data.append(here / "collect")
        run_train(replace(tcfg, data=list(data), out=here / "train"), progress=progress)
        checkpoint = here / "train"
        row = {"round": k, "beta": collected["beta"], "checkpoint": str(checkpoint)}
        row["collected"] = {
            key: collected[key]
            for key in (
                "episodes",
                "collected",
                "samples",
                "takeovers",
                "kept_policy_share",
                "skipped_by_reason",
                "seconds",
            )
        }
        row["eval"] = _evaluate(ecfg, checkpoint, here / "eval", jobs, progress)
        row["reads"] = checkpoint_reads(checkpoint, tcfg.eval_splits[0])
        rows.append(row)
    result = {"manifest": str(manifest), "split": ecfg.split, "strategy": ecfg.strategy, "rounds": rows}
    write_json_atomic(root / "rounds.json", result)
    table = rounds_table(rows)
    write_text_atomic(root / "rounds.md", f"{ecfg.dataset} {ecfg.split}, strategy {ecfg.strategy}\n\n{table}")
    return {**result, "out": str(root), "table": table}


def _pct(value: Any, ci: Any = None) -> str:
    if value is None:
        return "-"
    text = f"{100 * value:.1f}"
    return text + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")


def _acc(reads: dict[str, Any], key: str) -> str:
    return "-" if reads.get(key) is None else f"{reads[key]:.3f}"


def rounds_table(rows: list[dict[str, Any]]) -> str:
    """Markdown, one line per round: collected, the checkpoint's SR / SPL / NE (95% CI), STOP rate, the
    baselines' SR on the same episodes, and step-0 accuracy intact and with each read part swapped."""
    head = (
        "| round | beta | kept episodes (samples) | SR % | SPL % | NE m | STOP | stop SR | random SR | "
        "step-0 acc | grids swapped | instruction swapped | prev. actions swapped |"
    )
    lines = [head, "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        ev = r["eval"]
        cp, stop, rnd = ev.get("checkpoint", {}), ev.get("stop", {}), ev.get("random", {})
        col = r.get("collected")
        kept = "-" if not col else f"{col['collected']} of {col['episodes']} ({col['samples']})"
        ne = "-" if cp.get("ne") is None else f"{cp['ne']:.2f}"
        reads = r.get("reads") or {}
        acc = " | ".join(
            _acc(reads, k) for k in ("step0_intact", *(f"step0_{p}_swapped" for p in READ_PARTS))
        )
        beta = "-" if r["beta"] is None else f"{r['beta']:.3g}"
        lines.append(
            f"| {r['round']} | {beta} | {kept} | {_pct(cp.get('success'), cp.get('success_ci95'))} | "
            f"{_pct(cp.get('spl'))} | {ne} | {_pct(cp.get('stop_rate'))} | {_pct(stop.get('success'))} | "
            f"{_pct(rnd.get('success'))} | {acc} |"
        )
    return "\n".join(lines) + "\n"
