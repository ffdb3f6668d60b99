"""Seeded observation noise for training robustness (the paper's random masking and replacement).

Noise acts on :data:`~pipeline.obs.grids.Frame` values, never on prompt text, so the instruction, the
headers and the cell coordinates cannot change. Per grid cell and field, one uniform draw ``u`` decides:
``u < mask_*`` -> the label becomes ``mask_token``; ``u < mask_* + replace_*`` -> another label drawn
uniformly from the vocabulary (never the same one); otherwise it is kept. Depth: valid cells (> 0) get
additive Gaussian noise with standard deviation ``depth_jitter`` metres, clipped at 0.
The same frames, config and seed give the same output.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.colors import DEFAULT_COLOR_TABLE
from solnav.pipeline.obs.grids import Frame, Grid
from solnav.pipeline.obs.semantics import MPCAT40

MASK_TOKEN = "[MASK]"
"""The label a masked cell shows (noise masking, and a blanked grid in the reading ablation)."""

DEFAULT_SEMANTIC_VOCAB: tuple[str, ...] = tuple(n for n in MPCAT40 if n not in ("void", "unlabeled"))
"""Replacement vocabulary for semantics: mpcat40 without ``void`` and ``unlabeled``."""


@dataclass
class NoiseConfig:
    """Per-field rates (probabilities per cell) and the depth jitter (metres, standard deviation)."""

    mask_semantic: float = 0.0
    mask_color: float = 0.0
    replace_semantic: float = 0.0
    replace_color: float = 0.0
    depth_jitter: float = 0.0
    mask_token: str = MASK_TOKEN
    semantic_vocab: list[str] = field(default_factory=list)
    """Replacement labels for semantics; empty: :data:`DEFAULT_SEMANTIC_VOCAB`."""
    color_vocab: list[str] = field(default_factory=list)
    """Replacement labels for colours; empty: the default colour table's names."""

    def __post_init__(self) -> None:
        for name in ("mask_semantic", "mask_color", "replace_semantic", "replace_color"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
                raise PipelineError(f"noise: field {name!r}: expected a rate in [0, 1], got {v!r}")
        for f in ("semantic", "color"):
            if getattr(self, f"mask_{f}") + getattr(self, f"replace_{f}") > 1.0:
                raise PipelineError(f"noise: mask_{f} + replace_{f} exceeds 1")
        j = self.depth_jitter
        if isinstance(j, bool) or not isinstance(j, int | float) or not 0.0 <= j < float("inf"):
            raise PipelineError(f"noise: field 'depth_jitter': expected metres >= 0, got {j!r}")
        if (
            not isinstance(self.mask_token, str)
            or not self.mask_token
            or any(c in self.mask_token for c in ",;\n")
        ):
            raise PipelineError(
                f"noise: field 'mask_token': expected a non-empty string without ',', ';' or a newline, "
                f"got {self.mask_token!r}"
            )
        for name in ("semantic_vocab", "color_vocab"):
            vocab = getattr(self, name)
            if not all(isinstance(v, str) and v for v in vocab) or len(set(vocab)) != len(vocab):
                raise PipelineError(f"noise: field {name!r}: expected distinct non-empty strings")
            if len(vocab) == 1:
                raise PipelineError(f"noise: field {name!r}: replacement needs at least two labels")

    @property
    def active(self) -> bool:
        """Whether this config changes anything."""
        return any(
            getattr(self, k) > 0
            for k in ("mask_semantic", "mask_color", "replace_semantic", "replace_color", "depth_jitter")
        )


def _labels(
    labels: np.ndarray, u: np.ndarray, pick: np.ndarray, mask: float, replace: float, token: str, vocab: tuple
) -> np.ndarray:
    out = labels.copy()
    index = {v: i for i, v in enumerate(vocab)}
    for pos in zip(*np.nonzero(u < mask + replace), strict=True):
        if u[pos] < mask:
            out[pos] = token
            continue
        cur = index.get(labels[pos])
        if cur is None:  # a label outside the vocabulary (e.g. 'unknown'): any vocabulary label differs
            out[pos] = vocab[int(pick[pos] * len(vocab))]
        else:  # uniform over the other len(vocab) - 1 labels
            k = int(pick[pos] * (len(vocab) - 1))
            out[pos] = vocab[k + 1 if k >= cur else k]
    return out


def apply_noise(frames: Sequence[Frame], cfg: NoiseConfig, seed: int) -> list[Frame]:
    """Noisy copies of ``frames`` (inputs untouched); deterministic in (frames, cfg, seed)."""
    if not isinstance(cfg, NoiseConfig):
        raise PipelineError(f"apply_noise: expected a NoiseConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise PipelineError(f"apply_noise: seed must be an integer, got {seed!r}")
    if isinstance(frames, dict) or not isinstance(frames, Sequence):
        raise PipelineError("apply_noise: expected a list of frames")
    sem_vocab = tuple(cfg.semantic_vocab) or DEFAULT_SEMANTIC_VOCAB
    col_vocab = tuple(cfg.color_vocab) or DEFAULT_COLOR_TABLE.names
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    out: list[Frame] = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not all(isinstance(g, Grid) for g in frame.values()):
            raise PipelineError(f"apply_noise: frame {i}: expected a dict resolution -> Grid")
        noisy: Frame = {}
        for n in sorted(frame, reverse=True):
            g = frame[n]
            shape = g.depth.shape
            u_sem, p_sem, u_col, p_col = (rng.random(shape) for _ in range(4))
            jitter = rng.normal(0.0, 1.0, shape) * cfg.depth_jitter
            depth = g.depth.astype(np.float64)
            depth = np.where(depth > 0, np.maximum(depth + jitter, 0.0), depth).astype(np.float32)
            noisy[n] = Grid(
                depth,
                _labels(
                    g.semantic,
                    u_sem,
                    p_sem,
                    cfg.mask_semantic,
                    cfg.replace_semantic,
                    cfg.mask_token,
                    sem_vocab,
                ),
                _labels(g.color, u_col, p_col, cfg.mask_color, cfg.replace_color, cfg.mask_token, col_vocab),
            )
        out.append(noisy)
    return out
