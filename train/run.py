"""``pipeline run train``: LoRA fine-tune a text encoder with four action heads on samples shards.

The loop is HF ``Trainer`` (evaluation every ``eval_steps``, best checkpoint by validation step-0
accuracy, resume from the last checkpoint, activation checkpointing), so ``accelerate launch`` and
``torchrun`` run the same code on many GPUs. Every check of the inputs (model path, labels, empty splits,
prompts the frames cannot render, prompts that cannot fit) happens before the first training step.

Output dir: adapter + heads (``adapter_model.safetensors``, ``adapter_config.json``), ``tokenizer/``,
``train_config.json`` (resolved config, its hash, the resolved model source), ``label_map.json``,
``lengths.json`` (tokens per prompt, truncation counts), ``metrics.json``, ``curves.png`` and the Trainer
checkpoints under ``checkpoints/``. A finished output dir is not retrained; a different config refuses it.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.config import from_dict, to_dict
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError, SetupError, naming
from solnav.pipeline.hashing import digest_of
from solnav.pipeline.lock import out_dir_lock
from solnav.pipeline.logs import LOGGER, stage_log
from solnav.pipeline.obs.actions import ACTION_NAMES
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig, prompt_parts
from solnav.pipeline.outdir import check_out_dir
from solnav.pipeline.portable import public
from solnav.pipeline.report import heading, make_console
from solnav.pipeline.shards import write_json_atomic, write_text_atomic
from solnav.pipeline.spec import SPEC_FILE
from solnav.train.card import (
    base_model_record,
    checkpoint_spec,
    data_record,
    model_card,
    point_adapter_at_base,
)
from solnav.train.config import CONFIG_FILE, TrainConfig
from solnav.train.identity import (
    data_fingerprints,
    finished_run,
    model_fingerprints,
    train_identity,
    train_inputs,
)
from solnav.train.trainer import build_trainer, eval_subset, precision_flags, trainer_arguments


def training_prompt(cfg: TrainConfig, corpora: Sequence[Corpus]) -> PromptConfig:
    """The prompt config training renders: ``train.prompt``, else the one the corpora record."""
    if cfg.prompt is not None:
        return cfg.prompt
    known = {json.dumps(to_dict(c.prompt_config), sort_keys=True): c for c in corpora if c.prompt_config}
    if len(known) > 1:
        raise PipelineError(
            "train.prompt: the inputs record different prompt configs ("
            + ", ".join(str(c.root) for c in known.values())
            + "); set [train.prompt] to render one from their frames"
        )
    if not known:
        raise PipelineError("train.prompt: the inputs record no prompt config; set [train.prompt]")
    recorded = next(iter(known.values())).prompt_config
    assert recorded is not None
    return recorded


def needs_frames(
    cfg: TrainConfig, corpora: Sequence[Corpus], splits: Sequence[str], want: PromptConfig
) -> bool:
    """Whether any sample's text must be rendered from frames: training noise, a corpus whose stored
    prompts follow another config, or samples stored without a prompt (``--no-prompt``); part dropout
    and the auxiliary targets read the frames too."""
    if cfg.noise or cfg.part_dropout or cfg.aux_previous:
        return True
    return any(c.needs_frames(want, splits) for c in corpora)


def _console(progress: bool) -> Any:

    return make_console(quiet=not progress)


def _preflight(cfg: TrainConfig) -> None:
    """The checks that need nothing written, before the out dir is touched: the precision fits this
    machine, the model's tokenizer and config load, the corpora open (schemas at the door)."""
    from transformers import AutoConfig

    from solnav.pipeline.policy.model import load_tokenizer, resolve_model_source
    from solnav.train.data import open_corpora

    precision_flags(cfg.precision)
    source = resolve_model_source(cfg.model)
    load_tokenizer(source, cfg.pooling)
    try:
        AutoConfig.from_pretrained(source)
    except (OSError, ValueError) as exc:
        raise SetupError(f"train.model: cannot load the config of {source!r}: {exc}") from None
    open_corpora(cfg.data)


@contextmanager
def _writing(path: Path) -> Iterator[None]:
    """Name ``path`` when a save fails in a library that does not say which file (a full disk in
    transformers, safetensors or torch's ``PytorchStreamWriter``)."""
    try:
        with naming(path):
            yield
    except RuntimeError as exc:
        if "write" not in str(exc).lower() and type(exc).__name__ != "SafetensorError":
            raise
        raise PipelineError(f"{path}: cannot write ({' '.join(str(exc).split())[:300]})") from None


@dataclass
class _Prepared:
    """Everything training needs, checked before anything heavy is built."""

    source: str
    tokenizer: Any
    corpora: list[Corpus]
    prompt: PromptConfig
    render: bool
    noise: NoiseConfig | None
    max_length: int
    train_set: Any
    eval_full: dict[str, Any]
    selection_set: Any
    selection: dict[str, Any]
    lengths: dict[str, Any]
    weights: np.ndarray | None


def _prepare(cfg: TrainConfig, console: Any) -> _Prepared:
    """Every input check (model, corpora, labels, prompts the frames cannot render or that cannot fit)."""
    from transformers import AutoConfig

    from solnav.pipeline.policy.encoding import PromptEncoder
    from solnav.pipeline.policy.model import balanced_class_weights, load_tokenizer, resolve_model_source
    from solnav.train.data import PromptDataset, load_samples, open_corpora

    source = resolve_model_source(cfg.model)
    tokenizer = load_tokenizer(source, cfg.pooling)
    # only rank 0 writes the out dir: other ranks of a multi-process run use datasets' own cache
    cache = Path(cfg.out) / ".cache" if os.environ.get("RANK", "0") == "0" else None
    corpora = open_corpora(cfg.data)
    splits = [cfg.train_split, *cfg.eval_splits]
    train_ds = load_samples(corpora, cfg.train_split, cache)
    eval_sets = {s: load_samples(corpora, s, cache) for s in cfg.eval_splits}
    train_ds, selection_ds, selection = _selection(cfg, corpora, train_ds, eval_sets, cache)
    splits = list(dict.fromkeys([*splits, selection["split"]]))
    if cfg.max_train_samples and cfg.max_train_samples < len(train_ds):
        pick = np.random.default_rng(cfg.seed).choice(len(train_ds), cfg.max_train_samples, replace=False)
        train_ds = train_ds.select(np.sort(pick).tolist()).flatten_indices()
    prompt_cfg = training_prompt(cfg, corpora)
    render = needs_frames(cfg, corpora, splits, prompt_cfg)
    noise = from_dict(NoiseConfig, cfg.noise, "train.noise") if cfg.noise else None
    res = sorted(prompt_cfg.resolutions())
    stores = [c.frames(res, [s for s in splits if c.frame_files(s)]) if render else None for c in corpora]
    max_positions = getattr(AutoConfig.from_pretrained(source), "max_position_embeddings", None)
    max_length = min(cfg.max_length, int(max_positions or cfg.max_length))
    encoder = PromptEncoder(tokenizer, max_length, prompt_cfg)

    missing = sorted(set(cfg.part_dropout) - set(prompt_parts(prompt_cfg)))
    if missing:
        raise PipelineError(f"train.part_dropout: this prompt layout has no part {missing[0]!r}")

    def dataset(samples: Any, training: bool) -> PromptDataset:
        return PromptDataset(
            samples, encoder, corpora=corpora, prompt=prompt_cfg, stores=stores, noise=noise,
            noise_seed=cfg.noise_seed, fresh_noise=training and cfg.fresh_noise,
            part_dropout=cfg.part_dropout if training else {}, aux_previous=cfg.aux_previous,
        )  # fmt: skip

    train_set = dataset(train_ds, True)
    eval_full = {s: dataset(ds, False) for s, ds in eval_sets.items()}
    same = selection["holdout"] == 0 and selection["split"] in eval_full
    selection_set = eval_full[selection["split"]] if same else dataset(selection_ds, False)
    lengths = {
        s: d.length_report(cfg.length_stats_samples, cfg.seed)
        for s, d in {cfg.train_split: train_set, **eval_full}.items()
    }
    heading(console, "[bold]train[/]: tokens per prompt (before training)")
    for split, rep in lengths.items():
        t = rep["tokens_per_prompt"]
        console.print(
            f"{split}: {rep['measured']}/{rep['of']} prompts, tokens mean {t['mean']} p95 {t['p95']} "
            f"max {t['max']}; "
            f"truncated {rep['truncated']} ({100 * rep['truncated_fraction']:.1f}%), max_length {max_length}"
        )
    weights = None
    if cfg.class_weights == "balanced":
        steps = 1 if cfg.class_weight_labels == "step0" else None
        weights = balanced_class_weights(train_set.chunks, clamp=cfg.class_weight_clamp, steps=steps)
    return _Prepared(
        source,
        tokenizer,
        corpora,
        prompt_cfg,
        render,
        noise,
        max_length,
        train_set,
        eval_full,
        selection_set,
        selection,
        lengths,
        weights,
    )


def _selection(
    cfg: TrainConfig, corpora: Sequence[Corpus], train_ds: Any, eval_sets: dict[str, Any], cache: Path
) -> tuple[Any, Any, dict[str, Any]]:
    """``(training samples, selection samples, the record)``: ``train.selection``'s held-out episodes
    taken out of the training set or the reported split they come from (``eval_sets``, in place), and
    a warning for each way the selection overlaps what is trained on or reported."""
    from solnav.train.data import held_out_keys, load_samples, split_by_keys

    split = cfg.selection.split or cfg.eval_splits[0]
    if split == cfg.train_split:
        source = train_ds
    else:
        source = eval_sets[split] if split in eval_sets else load_samples(corpora, split, cache)
    keys = source.data.column("frames_key").to_pylist()
    record: dict[str, Any] = {"split": split, "holdout": cfg.selection.holdout, "of_episodes": len(set(keys))}
    warnings = []
    if cfg.selection.holdout:
        held = held_out_keys(keys, cfg.selection.holdout, "train.selection.holdout")
        selection_ds, rest = split_by_keys(source, held)
        if split == cfg.train_split:
            train_ds = rest
        elif split in eval_sets:
            eval_sets[split] = rest
        record["held_out"] = sorted(held)
        record["held_out_episodes"] = sorted(set(selection_ds.data.column("episode_id").to_pylist()))
    else:
        selection_ds = source
        if split in eval_sets:
            warnings.append(
                f"train.selection: the best checkpoint is selected on all of {split!r}, which is also "
                "reported (train.eval_splits), so its numbers are optimistic; set train.selection.holdout "
                "to select on held-out episodes that are not reported"
            )
        if split == cfg.train_split:
            warnings.append(
                f"train.selection: the best checkpoint is selected on the training split {split!r}"
            )
    record.update(
        episodes=len(set(selection_ds.data.column("frames_key").to_pylist())),
        samples=len(selection_ds),
        reported_includes_selection=split in eval_sets and not cfg.selection.holdout,
        warnings=warnings,
    )
    return train_ds, selection_ds, record


def _resolved(cfg: TrainConfig, chash: str, prep: _Prepared, spec: Any) -> dict[str, Any]:
    """``train_config.json``: what the checkpoint needs to be loaded and understood elsewhere."""
    from solnav.pipeline.policy.metrics import majority_classes

    data_prompt = next((c.prompt_config for c in prep.corpora if c.prompt_config is not None), None)
    return {
        "stage": "train",
        "config_hash": chash,
        "config": to_dict(cfg),
        # A package model is re-resolved where the output is loaded; a local dir or hub id is kept as is.
        "model_source": cfg.model if cfg.model.startswith("package:") else prep.source,
        "base_model": base_model_record(cfg.model, prep.source, cfg.model_hub_id),
        "max_length": prep.max_length,
        "prompt": to_dict(prep.prompt),
        "data_prompt": None if data_prompt is None else to_dict(data_prompt),
        "prompt_source": "rendered" if prep.render else "stored",
        "class_weights": None if prep.weights is None else [float(w) for w in prep.weights],
        "id2label": dict(enumerate(ACTION_NAMES)),
        "majority_classes": majority_classes(prep.train_set.chunks),
        "data": [data_record(c) for c in prep.corpora],
        "data_sha256": data_fingerprints(cfg.data, Path(cfg.out)),
        "model_sha256": model_fingerprints(cfg.model, Path(cfg.out)),
        "inputs_sha256": digest_of(train_inputs(cfg)),
        # readers refuse the checkpoint if it is gone, rather than skip the spec check
        "observation_spec": SPEC_FILE if spec is not None else None,
    }


def run(
    cfg: TrainConfig, *, progress: bool = True, callbacks: list[Any] | None = None, wait: bool = False
) -> dict[str, Any]:
    """Train, select the best checkpoint, save it, score it; returns the summary (also in metrics.json).
    The out dir is locked for the run: in a multi-process run (``accelerate launch``, ``torchrun``) rank 0
    holds the lock and every rank stops with its refusal; rank 0 releases it after every rank is done."""
    chash = train_identity(cfg)
    main = os.environ.get("RANK", "0") == "0"
    if main:
        check_out_dir(Path(cfg.out), "train", claim=CONFIG_FILE)
    _preflight(cfg)
    with _locked(Path(cfg.out), wait, main):
        done = finished_run(cfg, chash)
        if done is not None:
            return done
        with stage_log(Path(cfg.out), "train") if main else nullcontext() as log:
            if log is not None:
                log.info("train: %s, config hash %s, model %s", cfg.out, chash[:16], cfg.model)
            summary = _train(cfg, chash, progress, callbacks or [])
            if log is not None:
                log.info(
                    "train: %d steps, val step-0 accuracy %s", summary["steps"], summary["val_step0_accuracy"]
                )
            return summary


@contextmanager
def _locked(out: Path, wait: bool, main: bool) -> Iterator[None]:
    """The out-dir lock, held by rank 0. In a multi-process run every rank waits for rank 0's outcome:
    refused, every rank raises the same error (rather than waiting in a collective for a rank 0 that is
    gone); granted, rank 0 keeps it until every rank has finished."""
    if int(os.environ.get("WORLD_SIZE", "1")) < 2:
        with out_dir_lock(out, wait=wait):
            yield
        return
    import torch.distributed as dist
    from accelerate import PartialState

    PartialState()  # the process group Trainer uses (gloo on CPUs, nccl on GPUs)
    with ExitStack() as stack:
        refusal = [None]
        if main:
            try:
                stack.enter_context(out_dir_lock(out, wait=wait))
            except PipelineError as exc:
                refusal = [str(exc)]
        dist.broadcast_object_list(refusal, src=0)
        if refusal[0] is not None:
            raise PipelineError(refusal[0])
        try:
            yield
        finally:
            dist.barrier()


def _train(cfg: TrainConfig, chash: str, progress: bool, callbacks: list[Any]) -> dict[str, Any]:
    from transformers.trainer_utils import get_last_checkpoint

    console = _console(progress)
    out = Path(cfg.out)
    precision = precision_flags(cfg.precision)  # refused before any work, not after the token statistics
    prep = _prepare(cfg, console)
    for warning in prep.selection["warnings"]:
        logging.getLogger(f"{LOGGER}.train").warning("%s", warning)
    args = trainer_arguments(cfg, len(prep.train_set), progress, precision)
    spec = checkpoint_spec(prep.corpora, prep.prompt, prep.noise)
    resolved = public(_resolved(cfg, chash, prep, spec), out)  # published: no absolute path
    if args.should_save:  # the main process of a multi-GPU run; the claim before Trainer's first file
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / CONFIG_FILE, resolved)
        if spec is not None:
            write_json_atomic(out / SPEC_FILE, spec.to_dict())
        write_json_atomic(out / "label_map.json", {str(i): n for i, n in enumerate(ACTION_NAMES)})
        write_json_atomic(out / "lengths.json", prep.lengths)
        with _writing(out / "tokenizer"):
            prep.tokenizer.save_pretrained(str(out / "tokenizer"))
    trainer = build_trainer(cfg, prep, args, progress, callbacks)
    last = get_last_checkpoint(str(out / "checkpoints")) if (out / "checkpoints").is_dir() else None
    if last:
        console.print(f"resuming from {last}")
    t0 = time.perf_counter()
    with _writing(out / "checkpoints"):
        result = trainer.train(resume_from_checkpoint=last)
    train_seconds = time.perf_counter() - t0
    if args.should_save:
        with _writing(out / "adapter_model.safetensors"):
            trainer.model.save_pretrained(str(out))
        point_adapter_at_base(out, resolved["base_model"])
    return _score(cfg, prep, trainer, result, train_seconds, resolved, spec)


def _score(
    cfg: TrainConfig,
    prep: _Prepared,
    trainer: Any,
    result: Any,
    train_seconds: float,
    resolved: dict[str, Any],
    spec: Any,
) -> dict[str, Any]:
    """Score the selected model on every validation split; write metrics.json, curves.png, the card."""
    from solnav.pipeline.policy.metrics import chunk_metrics
    from solnav.train.metrics import plot_curves

    out, labels = Path(cfg.out), prep.train_set.chunks

    def scored(ds: Any) -> dict[str, Any]:
        pred = trainer.predict(eval_subset(cfg, ds))
        logits = pred.predictions[0] if isinstance(pred.predictions, tuple) else pred.predictions
        pred_chunks = np.asarray(logits).argmax(-1)
        gt = np.asarray(pred.label_ids)[:, : pred_chunks.shape[1]]  # without the auxiliary targets
        return chunk_metrics(pred_chunks, gt, resolved["majority_classes"])

    split_metrics = {split: scored(ds) for split, ds in prep.eval_full.items()}
    selection = prep.selection
    shared = prep.selection_set is prep.eval_full.get(selection["split"])
    sel = split_metrics[selection["split"]] if shared else scored(prep.selection_set)
    val = split_metrics[cfg.eval_splits[0]]
    summary = {
        "out": str(out),
        "model": cfg.model,
        "prompt_source": resolved["prompt_source"],
        "train_samples": len(prep.train_set),
        "steps": int(trainer.state.global_step),
        "best_checkpoint": trainer.state.best_model_checkpoint,
        "selection_split": selection["split"],
        "selection_holdout": selection["holdout"],
        "reported_includes_selection": selection["reported_includes_selection"],
        "selection_step0_accuracy": sel["step0_accuracy"],
        "val_split": cfg.eval_splits[0],
        "val_step0_accuracy": val["step0_accuracy"],
        "val_majority_step0_accuracy": val["majority_baseline"]["step0_accuracy"],
        "val_chunk_exact_match": val["chunk_exact_match"],
        "train_samples_per_second": round(float(result.metrics.get("train_samples_per_second", 0.0)), 2),
        "train_seconds": round(train_seconds, 1),
        "device": str(trainer.args.device),
        "truncated_train_prompts": prep.lengths[cfg.train_split]["truncated"],
        "train_tokens_mean": prep.lengths[cfg.train_split]["tokens_per_prompt"]["mean"],
        "warnings": selection["warnings"],
    }
    if not trainer.args.should_save:
        return summary
    with _writing(out / "curves.png"):
        plot_curves(trainer.state.log_history, out / "curves.png", sel["majority_baseline"]["step0_accuracy"])
    reads = _reads(cfg, prep, trainer)
    summary.update(_reads_summary(reads, cfg.eval_splits[0]))
    write_json_atomic(  # last but the card: its presence marks a finished run
        out / "metrics.json",
        {
            "summary": public(summary, out),
            "splits": split_metrics,
            "selection": {**selection, "metrics": sel},  # which episodes picked the checkpoint
            "warnings": selection["warnings"],
            "class_weights": resolved["class_weights"],
            "train_label_counts": np.bincount(labels.reshape(-1), minlength=len(ACTION_NAMES)).tolist(),
            "lengths": prep.lengths,
            "train": {k: v for k, v in result.metrics.items() if isinstance(v, (int, float))},
            "log_history": trainer.state.log_history,
            "reads": reads,
        },
    )
    write_text_atomic(
        out / "README.md",
        model_card(resolved, summary, split_metrics, spec, {**selection, "metrics": sel}, reads),
    )
    return summary


def _reads(cfg: TrainConfig, prep: _Prepared, trainer: Any) -> dict[str, Any]:
    """The reading report of the saved checkpoint on every validation split (as reported: without the
    selection's held-out trajectories)."""
    if not cfg.reads_samples:
        return {}
    from solnav.pipeline.policy.checkpoint import Policy
    from solnav.pipeline.policy.reads import reading_report

    policy = Policy.from_pretrained(cfg.out, device=str(trainer.args.device))
    held = set(prep.selection.get("held_out") or [])
    out = {}
    for split in cfg.eval_splits:
        corpus = next(c for c in prep.corpora if c.frame_files(split))
        exclude = held if split == prep.selection["split"] else set()
        out[split] = reading_report(
            policy, corpus, split, limit=cfg.reads_samples, seed=cfg.seed, exclude=exclude,
            batch_size=cfg.eval_batch_size,
        )  # fmt: skip
    return out


def _reads_summary(reads: dict[str, Any], split: str) -> dict[str, Any]:
    """The headline of the reading report: the first validation split's step-0 accuracy intact and
    with the grids (every block) swapped."""
    if split not in reads:
        return {}
    r = reads[split]
    return {
        "reads_step0_intact": r["intact"]["step0_accuracy"],
        "reads_step0_grids_swapped": r["parts"]["grids"]["step0_accuracy"],
    }
