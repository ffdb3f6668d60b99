"""``pipeline run eval``: closed-loop evaluation of one or more policies on one split.

Layout of ``out`` (one directory per policy, so baselines sit beside the checkpoint)::

    {out}/summary.json           every policy's summary + the metrics table
    {out}/metrics.md             the table (markdown)
    {out}/{policy}/config.json   the config this directory is bound to (a different one is refused)
    {out}/{policy}/episodes/{id}.json   one record per finished episode (written atomically: resume unit)
    {out}/{policy}/episodes.parquet     per-episode rows
    {out}/{policy}/summary.json         metrics over the selected episodes, skips with reasons
    {out}/{policy}/predictions_r2r.json | predictions_rxr.jsonl   leaderboard formats
    {out}/{policy}/maps/{id}.png        top-down maps (first ``maps`` episodes + ``map_episodes``)

A rerun evaluates only episodes without a record, so a killed eval resumes and ends with the same
summary. Every episode is independent (the random policy is seeded per episode), so the result does not
depend on ``jobs`` or on the executor.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from solnav.eval.agents import ABLATIONS, POLICIES, CheckpointAgent, policy_dir
from solnav.eval.behaviour import behaviour_table
from solnav.eval.config import EvalConfig, donor_corpus
from solnav.eval.maps import draw_overview
from solnav.eval.metrics import metrics_table, paired_difference, paired_table
from solnav.eval.observing import Observing, resolve_observing
from solnav.eval.outputs import finite
from solnav.eval.policy_eval import PolicyEval, selection_holdout
from solnav.eval.worker import cached_agent
from solnav.pipeline.episodes import read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.executors import worker_threads
from solnav.pipeline.lock import out_dir_lock
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.obs.segment import cached_segmenter
from solnav.pipeline.outdir import check_out_dir, entries, refuse_foreign
from solnav.pipeline.report import console
from solnav.pipeline.shards import write_json_atomic, write_text_atomic
from solnav.pipeline.sim import check_backend
from solnav.pipeline.stage import check_options


def _run_policy(
    cfg: EvalConfig,
    policy: str,
    prompt: PromptConfig,
    obs: Observing,
    *,
    progress: bool,
    jobs: int,
    executor: str,
    address: str | None,
    warnings: list[str],
    exclude: set[str],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """One policy's summary and episode records."""
    threads = worker_threads(executor, jobs)
    stage = PolicyEval(cfg, policy, prompt, obs, threads, exclude)
    stage.warnings = warnings
    summary = stage.run(progress=progress, executor=executor, jobs=jobs, address=address)
    summary.pop("seconds", None)
    return summary, stage.records


def _absolute(cfg: EvalConfig) -> EvalConfig:
    def a(p: Path | None) -> Path | None:
        return None if p is None else Path(p).expanduser().absolute()

    return dataclasses.replace(
        cfg,
        episodes=a(cfg.episodes),
        scenes=a(cfg.scenes),
        out=a(cfg.out),
        checkpoint=a(cfg.checkpoint),
        color_table=a(cfg.color_table),
        offline=a(cfg.offline),
        donors=a(cfg.donors),
    )


PAIRED_BASELINES = ("stop", "random")
"""Baselines every other policy is compared with, episode by episode."""


def paired_against_baselines(records: dict[str, list[dict[str, Any]]], seed: int = 0) -> dict[str, Any]:
    """``{policy: {baseline: paired_difference}}`` for every policy against ``stop`` and ``random`` when
    they ran on the same split: differences on the same episodes, with paired bootstrap intervals."""
    out: dict[str, Any] = {}
    for name, rows in records.items():
        if name in PAIRED_BASELINES or name == "oracle":
            continue
        against = {b: paired_difference(rows, records[b], seed) for b in PAIRED_BASELINES if b in records}
        if against:
            out[name] = against
    return out


def max_steps_warnings(cfg: EvalConfig) -> list[str]:
    """A warning when ``max_steps`` is below the longest gt path of the split: those episodes cannot be
    completed even by the expert (the oracle's SR drops, a checkpoint's too, silently otherwise)."""
    roles = cfg.roles if cfg.dataset == "rxr" else ("guide",)
    split = read_split(
        cfg.dataset, cfg.episodes, cfg.split, cfg.scenes, roles=roles, languages=cfg.languages or None,
        need_actions=True, require_gt=False,
    )  # fmt: skip
    lengths = [len(e.gt_actions) for e in split.episodes if e.gt_actions]
    longer = sum(n > cfg.max_steps for n in lengths)
    if not longer:
        return []
    return [
        f"eval.max_steps={cfg.max_steps} is below the longest gt path of split {cfg.split!r} "
        f"({max(lengths)} actions): {longer} of {len(lengths)} episodes cannot be completed even by the "
        "expert"
    ]


def _check_donors(cfg: EvalConfig) -> None:
    """``checkpoint:grids_swapped`` needs a corpus with samples and frames of the split: checked before
    anything is evaluated (a missing one is a config fault, never a per-episode skip)."""
    if "checkpoint:grids_swapped" not in cfg.policies:
        return
    from solnav.pipeline.corpus import Corpus

    donors = donor_corpus(cfg)
    if donors is None:
        raise PipelineError(
            "eval.policies: 'checkpoint:grids_swapped' needs a corpus to take grids from "
            "(set eval.offline or eval.donors)"
        )
    corpus = Corpus.open(donors)
    if cfg.split not in corpus.splits or not corpus.frame_files(cfg.split):
        raise PipelineError(f"eval.donors: {donors} has no samples and frames of split {cfg.split!r}")


def _checkpoint(cfg: EvalConfig) -> CheckpointAgent | None:
    """The trained policy, loaded once in this process (workers load their own)."""
    if not any(p.startswith("checkpoint") for p in cfg.policies):
        return None
    cp = cached_agent(cfg, "checkpoint")
    assert isinstance(cp, CheckpointAgent)
    return cp


SUMMARY_FILES = ("summary.json", "metrics.md", "overview.png")
"""What eval writes beside the policies' directories."""


def check_eval_out(out: Path) -> None:
    """The eval out dir holds one directory per policy (each checked as any stage's output is) and the
    tables eval writes beside them once a policy has run there; anything else is refused, read only."""
    if out.exists() and not out.is_dir():
        raise PipelineError(f"{out}: not a directory (an output directory is needed)")
    dirs = [policy_dir(p) for p in (*POLICIES, *(f"checkpoint:{a}" for a in ABLATIONS))]
    claimed = [check_out_dir(out / d, "eval") for d in dirs]
    if out.is_dir():
        ours = set(dirs) | (set(SUMMARY_FILES) if any(claimed) else set())
        refuse_foreign(out, [n for n in entries(out) if n not in ours], "eval")


OFFLINE_BATCH = 8
"""Batch size of the teacher-forced scores (predictions do not depend on it)."""


def _offline(cfg: EvalConfig, data: Path, cp: CheckpointAgent) -> dict[str, Any]:
    """The checkpoint's teacher-forced scores on ``eval.offline`` (:meth:`Policy.score`, the one offline
    scorer) and its reading report, written to ``checkpoint/offline.json``."""
    from solnav.pipeline.corpus import Corpus

    corpus = Corpus.open(data)
    scores = cp.policy.score(
        corpus,
        cfg.split,
        limit=cfg.offline_limit,
        batch_size=OFFLINE_BATCH,
        allow=cfg.allow_spec_mismatch,
        prompts=cfg.offline_prompts,
    )
    if cfg.reads_samples:
        scores["reads"] = cp.policy.reads(
            corpus, cfg.split, limit=cfg.reads_samples, seed=cfg.seed,
            allow=cfg.allow_spec_mismatch, include_selection=cfg.selection_episodes == "include",
        )  # fmt: skip
    write_json_atomic(cfg.out / "checkpoint" / "offline.json", scores)
    return scores


def run(
    cfg: EvalConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Evaluate every policy of ``cfg.policies``; returns the summaries and the metrics table."""
    cfg = _absolute(cfg)
    check_options(executor, jobs)
    if not cfg.episodes.is_dir():
        raise PipelineError(f"eval.episodes: {cfg.episodes}: not a directory")
    if not cfg.scenes.is_dir():
        raise PipelineError(f"eval.scenes: {cfg.scenes}: not a directory")
    cp = _checkpoint(cfg)
    _check_donors(cfg)
    obs, prompt = resolve_observing(cfg, cp)
    check_backend(obs.sim)  # what every episode loads, loaded once before anything is written
    if cfg.segment is not None:
        cached_segmenter(cfg.segment)
    check_eval_out(cfg.out)
    exclude, selection_warnings = selection_holdout(cfg)
    warnings = max_steps_warnings(cfg) + selection_warnings
    for w in warnings if progress else []:
        console.print(f"[yellow]eval: {w}[/]")
    with out_dir_lock(cfg.out, wait=wait):
        summaries, records = {}, {}
        for policy in cfg.policies:
            summaries[policy], records[policy] = _run_policy(
                cfg, policy, prompt, obs, progress=progress, jobs=jobs, executor=executor, address=address,
                warnings=warnings, exclude=exclude,
            )  # fmt: skip
        if cfg.offline is not None and cp is not None and "checkpoint" in summaries:
            summaries["checkpoint"]["offline"] = _offline(cfg, cfg.offline, cp)
        paired = paired_against_baselines(records, cfg.seed)
        table = metrics_table({p: s["metrics"] or {} for p, s in summaries.items()})
        table += "\n" + behaviour_table({p: s["behaviour"] for p, s in summaries.items()})
        if paired:
            table += "\n" + paired_table(paired)
        if "checkpoint" in summaries and "reads" in (summaries["checkpoint"].get("offline") or {}):
            from solnav.pipeline.policy.reads import reading_table

            table += "\nwhat the checkpoint reads (teacher-forced):\n\n"
            table += reading_table(summaries["checkpoint"]["offline"]["reads"])
        header = f"{cfg.dataset} {cfg.split}, strategy {cfg.strategy}, dtw {cfg.dtw}\n\n"
        write_text_atomic(cfg.out / "metrics.md", header + table)
        draw_overview(
            records, cfg.out / "overview.png",
            success_distance=cfg.success_distance, title=f"{cfg.dataset} {cfg.split}",
        )  # fmt: skip
        result = {
            "out": str(cfg.out),
            "split": cfg.split,
            "strategy": cfg.strategy,
            "warnings": warnings,
            "selection_excluded": sorted(exclude),
            "spec_mismatches": list(obs.mismatches),
            "policies": {p: finite(s) for p, s in summaries.items()},
            "paired": finite(paired),
            "table": table,
        }
        write_json_atomic(cfg.out / "summary.json", {k: v for k, v in result.items() if k != "out"})
    if not any(s["episodes_evaluated"] for s in summaries.values()):
        reasons = {p: s["skip_reasons"] for p, s in summaries.items()}
        raise PipelineError(
            f"{cfg.out}: no episode of split {cfg.split!r} was evaluated (eval.limit / eval.episode_ids "
            f"select none, or every episode was skipped: {reasons}); see summary.json"
        )
    return result
