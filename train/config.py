"""The ``[train]`` table of a job manifest: the recipe (model, pooling, heads, LoRA, optimiser, steps),
the data, the checkpoint selection and the prompt layout to train on."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PROMPT_PARTS, PromptConfig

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
