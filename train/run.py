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

import inspect
import json
import logging
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from solnav.pipeline.config import config_hash, from_dict, to_dict
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError, SetupError, naming
from solnav.pipeline.hashing import fingerprints, first_change, local_files
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.lock import out_dir_lock
from solnav.pipeline.logs import LOGGER, stage_log
from solnav.pipeline.obs.actions import ACTION_NAMES
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PROMPT_PARTS, PromptConfig, prompt_parts
from solnav.pipeline.outdir import check_out_dir, read_claim
from solnav.pipeline.portable import portable_name, public
from solnav.pipeline.report import heading, make_console
from solnav.pipeline.shards import num_rows, read_table, shard_files, write_json_atomic, write_text_atomic
from solnav.pipeline.spec import SPEC_FILE
from solnav.train.card import (
    base_model_record,
    checkpoint_spec,
    data_record,
    model_card,
    point_adapter_at_base,
)

CONFIG_FILE = "train_config.json"


@dataclass
class LoraSettings:
    """LoRA on the attention projections (q / k / v / o unless ``target_modules`` names others)."""

    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    target_modules: list[str] = field(default_factory=list)
    layers: list[int] = field(default_factory=list)
    """Encoder layer indices that get LoRA (empty: all); negative counts from the top (-1: last)."""


@dataclass
class SelectionSettings:
    """Where the best checkpoint is chosen. Selecting on a split that is also reported makes its numbers
    optimistic, so the shipped real-data manifests hold out part of ``val_seen`` for it."""

    split: str = ""
    """The split whose samples pick the best checkpoint ("": the first of ``eval_splits``)."""
    holdout: float = 0.0
    """Episodes (trajectories) of ``split`` held out for selection: a fraction in (0, 1) or a count >= 1;
    they are left out of that split's reported metrics, and out of training when ``split`` is
    ``train_split``. 0: select on the whole split (warned when it is reported or trained on)."""

    def __post_init__(self) -> None:
        if self.holdout < 0:
            raise PipelineError(f"train.selection.holdout: expected >= 0, got {self.holdout}")


@dataclass
class TrainConfig:
    """The ``[train]`` table. Defaults are the paper's real config (Qwen3-Embedding-0.6B on GPUs)."""

    data: list[Path] = field(default_factory=lambda: [Path("out/demo/convert")])
    """Convert / augment output dirs (each with samples/ and, for rendering, frames/)."""
    out: Path = Path("out/train")
    train_split: str = "train"
    eval_splits: list[str] = field(default_factory=lambda: ["val_unseen"])
    """Validation splits, all reported in metrics.json (without ``selection``'s held-out episodes)."""
    selection: SelectionSettings = field(default_factory=SelectionSettings)
    model: str = "Qwen/Qwen3-Embedding-0.6B"
    """Hub id, local dir, or ``package:<module>`` (a package that ships a model dir)."""
    model_hub_id: str = ""
    """The base model's hub id, recorded in the checkpoint (``adapter_config.json``, model card) when
    ``model`` is a local dir or a package; known packages are filled in (``train.card.PACKAGE_HUB_IDS``)."""
    pooling: Literal["last_token", "mean", "cls"] = "last_token"
    head: Literal["linear", "mlp"] = "linear"
    head_hidden: int = 0
    """Hidden width of the ``mlp`` head (0: the encoder's hidden size)."""
    head_dropout: float = 0.1
    max_length: int = 4096
    """Token budget per prompt (capped by the encoder's position table)."""
    lora: LoraSettings = field(default_factory=LoraSettings)
    prompt: PromptConfig | None = None
    """None: train on the stored prompts. A table: use stored prompts if they were rendered with exactly
    this config, else render from the frames shards."""
    noise: dict[str, Any] = field(default_factory=dict)
    """Training-time observation noise (``NoiseConfig`` fields); non-empty implies rendering."""
    fresh_noise: bool = False
    """Draw new noise every epoch (else one fixed draw per sample)."""
    noise_seed: int = 0
    part_dropout: dict[str, float] = field(default_factory=dict)
    """Per prompt part (``prev_actions``, ``instruction``, ``grids.short``, ...: the names of
    ``pipeline.obs.prompt.PROMPT_PARTS``), the probability that a training prompt shows it blanked
    (previous actions ``none``, no instruction, grids masked), drawn per sample and epoch from
    ``noise_seed``: the model cannot lean on that part alone. Validation prompts are intact."""
    aux_previous: int = 0
    """Auxiliary heads that predict the last ``aux_previous`` actions taken before the current step
    (training only): the frames show them, so they teach the encoder to read the change between grids."""
    aux_weight: float = 0.5
    """Weight of the auxiliary loss beside the chunk loss."""
    encoder_layers: int = 0
    """Keep only the first N layers of the pretrained encoder (0: all): faster steps on a CPU budget."""
    class_weights: Literal["balanced", "none"] = "balanced"
    class_weight_labels: Literal["step0", "all"] = "step0"
    """Labels the balanced weights count: ``step0`` (the next action; the authors' code) or ``all`` four
    chunk steps (the stop padding of the last steps then inflates the stop count)."""
    class_weight_clamp: list[float] = field(default_factory=lambda: [0.1, 10.0])
    """[min, max] for the balanced weights (the authors' [0.1, 10]); [] for no clamp."""
    learning_rate: float = 2e-4
    head_learning_rate: float = 0.0
    """Learning rate of the heads (0: ``learning_rate``); fresh heads can take a larger step than LoRA."""
    weight_decay: float = 0.0
    lr_scheduler: str = "linear"
    warmup_steps: int = 0
    epochs: float = 10.0
    max_steps: int = -1
    batch_size: int = 8
    eval_batch_size: int = 16
    grad_accum: int = 1
    eval_steps: int = 500
    logging_steps: int = 10
    save_total_limit: int = 2
    precision: Literal["auto", "bf16", "fp16", "fp32"] = "auto"
    """auto: bf16 on a GPU that supports it, else fp16 on GPU, fp32 on CPU."""
    gradient_checkpointing: bool = False
    seed: int = 0
    num_workers: int = 0
    max_train_samples: int = 0
    """Train on N samples drawn with ``seed`` (0: all); for quick runs."""
    max_eval_samples: int = 0
    """Score each validation split on N of its samples drawn with ``seed`` (0: all), during training and
    for metrics.json; the count is recorded there."""
    length_stats_samples: int = 2000
    """Samples per split measured for the length report before training (0: all)."""
    reads_samples: int = 400
    """Seeded samples per validation split for the reading report in metrics.json and the model card
    (the step-0 accuracy with each prompt part taken from another sample; 0: not measured)."""

    def __post_init__(self) -> None:
        if not self.model.strip():  # "" would resolve to the current directory as a local model
            raise PipelineError("train.model: expected a hub id or a local path, got an empty string")
        for name in (
            "batch_size",
            "eval_batch_size",
            "grad_accum",
            "eval_steps",
            "logging_steps",
            "max_length",
        ):
            if getattr(self, name) < 1:
                raise PipelineError(f"train.{name}: expected an integer >= 1, got {getattr(self, name)}")
        if not self.eval_splits:
            raise PipelineError("train.eval_splits: at least one validation split is needed")
        if self.class_weight_clamp and (
            len(self.class_weight_clamp) != 2
            or not 0 < self.class_weight_clamp[0] <= self.class_weight_clamp[1]
        ):
            raise PipelineError(
                f"train.class_weight_clamp: expected [] or [min, max], got {self.class_weight_clamp}"
            )
        if not self.data:
            raise PipelineError("train.data: no input directory")
        if self.head_learning_rate < 0:
            raise PipelineError(f"train.head_learning_rate: expected >= 0, got {self.head_learning_rate}")
        for part, rate in self.part_dropout.items():
            if part not in PROMPT_PARTS:
                raise PipelineError(
                    f"train.part_dropout: {part!r} is not a prompt part ({', '.join(PROMPT_PARTS)})"
                )
            if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 <= rate <= 1:
                raise PipelineError(f"train.part_dropout.{part}: expected a probability, got {rate!r}")
        for name in ("aux_previous", "encoder_layers"):
            if getattr(self, name) < 0:
                raise PipelineError(f"train.{name}: expected an integer >= 0, got {getattr(self, name)}")


def precision_flags(precision: str) -> dict[str, bool]:
    """The ``bf16`` / ``fp16`` (and, for bf16 on a CPU, ``use_cpu``) flags of TrainingArguments for
    ``train.precision``. bf16 runs on a CPU where torch computes in it (autocast); fp16 needs a GPU."""
    import torch
    from transformers.utils import is_torch_bf16_available_on_device

    cuda = torch.cuda.is_available()
    if precision == "auto":
        precision = ("bf16" if torch.cuda.is_bf16_supported() else "fp16") if cuda else "fp32"
    if precision == "fp16" and not cuda:
        raise PipelineError("train.precision: 'fp16' needs a GPU; none is visible (use 'bf16' or 'fp32')")
    if precision == "bf16" and not cuda and not is_torch_bf16_available_on_device("cpu"):
        raise PipelineError("train.precision: 'bf16': no GPU is visible and torch has no bf16 on this CPU")
    cpu_bf16 = {"use_cpu": True} if precision == "bf16" and not cuda else {}  # transformers asks for it
    return {"bf16": precision == "bf16", "fp16": precision == "fp16", **cpu_bf16}


def training_arguments(**kwargs: Any) -> Any:
    """``TrainingArguments`` under the names the installed transformers uses: 4.x spells two of them
    ``evaluation_strategy`` / ``gradient_checkpointing``, 5.x ``eval_strategy`` /
    ``activation_checkpointing``."""
    from transformers import TrainingArguments

    params = inspect.signature(TrainingArguments.__init__).parameters
    renames = {"eval_strategy": "evaluation_strategy", "activation_checkpointing": "gradient_checkpointing"}
    for new, old in renames.items():
        if new in kwargs and new not in params and old in params:
            kwargs[old] = kwargs.pop(new)
    return TrainingArguments(**kwargs)


def head_lr_optimizer(model: Any, cfg: TrainConfig) -> Any:
    """AdamW with the heads in their own group at ``head_learning_rate``; None (Trainer's own optimizer)
    when that is unset. Trainer still builds the scheduler, which scales both groups alike."""
    if not cfg.head_learning_rate:
        return None
    import torch

    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    heads = [p for n, p in trainable if ".heads." in n or n.startswith("heads.")]
    rest = [p for n, p in trainable if not (".heads." in n or n.startswith("heads."))]
    if not heads:
        raise PipelineError("train.head_learning_rate: the model has no trainable head parameters")
    groups = [
        {"params": rest, "lr": cfg.learning_rate},
        {"params": heads, "lr": cfg.head_learning_rate},
    ]
    return torch.optim.AdamW(groups, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)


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
    for c in corpora:
        if not c.stored_matches(want):
            return True
        for s in splits:
            if any(num_rows(f) and _nulls(f) for f in c.sample_files(s)):
                return True
    return False


def _nulls(path: Path) -> int:
    return read_table(path, columns=["prompt"]).column("prompt").null_count


def _console(progress: bool) -> Any:

    return make_console(quiet=not progress)


def _finished(cfg: TrainConfig, chash: str) -> dict[str, Any] | None:
    """A finished run's summary; refuses an out dir bound to another config or other data once it holds
    results (a checkpoint, metrics); a claim without any (a run that stopped before its first
    checkpoint) is simply trained again."""
    out = Path(cfg.out)
    cfg_path = out / CONFIG_FILE
    if not cfg_path.is_file():
        return None
    prev = read_claim(cfg_path)
    started = (out / "metrics.json").is_file() or any((out / "checkpoints").glob("checkpoint-*"))
    if prev.get("config_hash") != chash and started:
        raise PipelineError(
            f"{out}: holds a train run with config hash {prev.get('config_hash')}, this config hashes to "
            f"{chash}; use another train.out or remove it"
        )
    if not started:
        return None
    for key, what, now in (
        ("data_sha256", "data", data_fingerprints(cfg.data, out)),
        ("model_sha256", "a base model", model_fingerprints(cfg.model, out)),
    ):
        recorded = prev.get(key)
        if isinstance(recorded, dict) and recorded != now:
            raise PipelineError(
                f"{out}: was trained on other {what} ({first_change(recorded, now)}); use another train.out "
                "or remove it (a changed input is never reported as already trained)"
            )
    if not (out / "metrics.json").is_file():
        return None
    summary = read_json(out / "metrics.json").get("summary")
    if not isinstance(summary, dict):
        return None  # an unfinished or damaged record: train (resuming from the last checkpoint)
    return {**summary, "out": str(out), "skipped": "already trained with this config"}


def data_fingerprints(data: Sequence[Path], out: Path) -> dict[str, str]:
    """sha256 of every file training reads from each corpus, by content (cached by path, size and
    mtime): its ``manifest.json`` and every samples and frames shard, so an edited shard is never
    "already trained"; keyed ``data<i>/<file>`` (``train.data[i]``), so ``train_config.json`` names no
    local path."""
    files: list[Path] = []
    for d in map(Path, data):
        files += [d / "manifest.json"] if (d / "manifest.json").is_file() else []
        files += shard_files(d, "samples") + shard_files(d, "frames")
    roots = {f"data{i}": Path(d) for i, d in enumerate(data)}
    return {portable_name(p, out, roots): h for p, h in fingerprints(files).items()}


def model_fingerprints(model: str, out: Path) -> dict[str, str]:
    """sha256 of every file of a local base model, keyed ``model/<file>``: weights changed in place are
    never "already trained"; a hub id has none (the hub's revision names it)."""
    from solnav.pipeline.policy.model import resolve_model_source

    root = Path(resolve_model_source(model))
    return {portable_name(p, out, {"model": root}): h for p, h in fingerprints(local_files(root)).items()}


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


def _arguments(cfg: TrainConfig, train_samples: int, progress: bool, precision: dict[str, bool]) -> Any:
    """TrainingArguments: evaluate and checkpoint every ``eval_steps``, keep the best by step-0 accuracy."""
    import torch

    steps_per_epoch = -(-train_samples // (cfg.batch_size * cfg.grad_accum))
    total_steps = cfg.max_steps if cfg.max_steps > 0 else int(np.ceil(steps_per_epoch * cfg.epochs))
    eval_steps = max(1, min(cfg.eval_steps, total_steps))
    return training_arguments(
        output_dir=str(Path(cfg.out) / "checkpoints"),
        per_device_train_batch_size=cfg.batch_size,
        per_device_eval_batch_size=cfg.eval_batch_size,
        gradient_accumulation_steps=cfg.grad_accum,
        learning_rate=cfg.learning_rate,
        weight_decay=cfg.weight_decay,
        lr_scheduler_type=cfg.lr_scheduler,
        warmup_steps=cfg.warmup_steps,
        num_train_epochs=cfg.epochs,
        max_steps=cfg.max_steps,
        eval_strategy="steps",
        eval_steps=eval_steps,
        save_strategy="steps",
        save_steps=eval_steps,
        save_total_limit=cfg.save_total_limit,
        load_best_model_at_end=True,
        metric_for_best_model="step0_accuracy",
        greater_is_better=True,
        logging_steps=cfg.logging_steps,
        activation_checkpointing=cfg.gradient_checkpointing,
        seed=cfg.seed,
        data_seed=cfg.seed,
        dataloader_num_workers=cfg.num_workers,
        dataloader_pin_memory=torch.cuda.is_available(),
        label_names=["labels"],
        remove_unused_columns=False,
        report_to="none",
        disable_tqdm=not progress,
        **precision,
    )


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
        # readers refuse the checkpoint if it is gone, rather than skip the spec check
        "observation_spec": SPEC_FILE if spec is not None else None,
    }


def _subset(cfg: TrainConfig, ds: Any) -> Any:
    """``max_eval_samples`` of a validation set, drawn with the run's seed (the same draw every time)."""
    import torch

    if not cfg.max_eval_samples or cfg.max_eval_samples >= len(ds):
        return ds
    idx = np.sort(np.random.default_rng(cfg.seed).choice(len(ds), cfg.max_eval_samples, replace=False))
    return torch.utils.data.Subset(ds, idx.tolist())


def _trainer(cfg: TrainConfig, prep: _Prepared, args: Any, progress: bool, callbacks: list[Any]) -> Any:
    """The policy (LoRA + heads) and HF Trainer, validating on the selection samples."""
    from transformers import Trainer, TrainerCallback

    from solnav.pipeline.policy.encoding import ChunkCollator
    from solnav.pipeline.policy.model import build_policy
    from solnav.train.metrics import trainer_metrics

    model = build_policy(
        prep.source,
        pooling=cfg.pooling,
        head=cfg.head,
        head_hidden=cfg.head_hidden,
        head_dropout=cfg.head_dropout,
        lora_r=cfg.lora.r,
        lora_alpha=cfg.lora.alpha,
        lora_dropout=cfg.lora.dropout,
        target_modules=cfg.lora.target_modules,
        lora_layers=cfg.lora.layers,
        seed=cfg.seed,
        encoder_layers=cfg.encoder_layers,
        aux_steps=cfg.aux_previous,
        aux_weight=cfg.aux_weight,
    )
    model.set_class_weights(prep.weights)
    train_set = prep.train_set

    class EpochCallback(TrainerCallback):
        """Fresh noise per epoch: tell the dataset which epoch starts."""

        def on_epoch_begin(self, args: Any, state: Any, control: Any, **kwargs: Any) -> None:
            train_set.set_epoch(int(state.epoch or 0))

    trainer = Trainer(
        model=model,
        args=args,
        optimizers=(head_lr_optimizer(model, cfg), None),
        data_collator=ChunkCollator(prep.tokenizer),
        train_dataset=train_set,
        eval_dataset=_subset(cfg, prep.selection_set),
        compute_metrics=trainer_metrics,
        callbacks=[EpochCallback(), *callbacks],
    )
    if not progress:
        from transformers.trainer_callback import PrinterCallback

        trainer.remove_callback(PrinterCallback)  # it prints log dicts to stdout, which --json owns
    return trainer


def run(
    cfg: TrainConfig, *, progress: bool = True, callbacks: list[Any] | None = None, wait: bool = False
) -> dict[str, Any]:
    """Train, select the best checkpoint, save it, score it; returns the summary (also in metrics.json).
    The out dir is locked for the run: in a multi-process run (``accelerate launch``, ``torchrun``) rank 0
    holds the lock and every rank stops with its refusal; rank 0 releases it after every rank is done."""
    chash = config_hash(cfg)
    main = os.environ.get("RANK", "0") == "0"
    if main:
        check_out_dir(Path(cfg.out), "train", claim=CONFIG_FILE)
    _preflight(cfg)
    with _locked(Path(cfg.out), wait, main):
        done = _finished(cfg, chash)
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
    args = _arguments(cfg, len(prep.train_set), progress, precision)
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
    trainer = _trainer(cfg, prep, args, progress, callbacks)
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
        pred = trainer.predict(_subset(cfg, ds))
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
