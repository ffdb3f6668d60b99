"""The HF ``Trainer`` wiring of a training run: precision flags, ``TrainingArguments``, the optimiser with
its own head learning rate, and the trainer that validates on the selection samples."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.train.config import TrainConfig

if TYPE_CHECKING:
    from solnav.train.run import _Prepared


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


def trainer_arguments(
    cfg: TrainConfig, train_samples: int, progress: bool, precision: dict[str, bool]
) -> Any:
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


def eval_subset(cfg: TrainConfig, ds: Any) -> Any:
    """``max_eval_samples`` of a validation set, drawn with the run's seed (the same draw every time)."""
    import torch

    if not cfg.max_eval_samples or cfg.max_eval_samples >= len(ds):
        return ds
    idx = np.sort(np.random.default_rng(cfg.seed).choice(len(ds), cfg.max_eval_samples, replace=False))
    return torch.utils.data.Subset(ds, idx.tolist())


def build_trainer(cfg: TrainConfig, prep: _Prepared, args: Any, progress: bool, callbacks: list[Any]) -> Any:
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
        eval_dataset=eval_subset(cfg, prep.selection_set),
        compute_metrics=trainer_metrics,
        callbacks=[EpochCallback(), *callbacks],
    )
    if not progress:
        from transformers.trainer_callback import PrinterCallback

        trainer.remove_callback(PrinterCallback)  # it prints log dicts to stdout, which --json owns
    return trainer
