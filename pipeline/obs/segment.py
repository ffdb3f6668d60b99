"""Semantics from a segmentation model, for frames that carry no semantic labels (robot logs, RGB-only
LeRobot exports): any ``transformers`` semantic-segmentation model, its label set mapped to mpcat40.

The model is loaded with ``AutoModelForSemanticSegmentation.from_pretrained(hub id or local dir)`` (or
``AutoModelForUniversalSegmentation``, where Mask2Former registers) and
its ``AutoImageProcessor`` (SegFormer, Mask2Former, UperNet, BEiT, DPT ...), run in batches under
``torch.inference_mode`` on CPU or GPU; the processor's ``post_process_semantic_segmentation`` gives
per-pixel label ids at the frame's size for mask-classification models (Mask2Former ...); per-pixel
logit models (SegFormer ...) take the argmax at their output resolution, resized to the frame by
nearest pixel centre (:func:`_nearest` says why). Label ids go through the
label map (``pipeline/data/ade20k_mpcat40.toml`` by default, matched by the model's label *names*) to
mpcat40 ids; a label the map does not know becomes :data:`UNKNOWN_ID`, which the grids print as
``unknown``. Nothing is downloaded unless the user names a hub id that is not cached.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.compat import tomllib
from solnav.pipeline.config import read_toml
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.obs.semantics import MPCAT40, MPCAT40_INDEX, UNKNOWN_CATEGORY, normalize_category

DEFAULT_LABEL_MAP = "ade20k_mpcat40.toml"
UNKNOWN_ID = len(MPCAT40)
"""The mpcat40 id of a label the map does not know: outside the table, so the grids print ``unknown``."""


@dataclass
class SegmentConfig:
    """The ``segment`` table: which model gives the semantics, where it runs, how labels map."""

    model: str = ""
    """Hub id (``nvidia/segformer-b0-finetuned-ade-512-512``) or local directory; empty: no model."""
    device: str = "cpu"
    """``cpu``, ``cuda``, ``cuda:1`` ...; ``auto``: the first GPU if there is one."""
    batch_size: int = 8
    label_map: Path | None = None
    """A label map TOML (same keys as the shipped ADE20K map); default: the shipped map."""

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise PipelineError(f"segment.batch_size: must be >= 1, got {self.batch_size}")


@dataclass(frozen=True)
class LabelMap:
    """Model label name (normalised) -> mpcat40 name (or ``unknown``)."""

    source: str
    names: dict[str, str]

    def lut(self, id2label: Mapping[int, str]) -> np.ndarray:
        """Model label id -> mpcat40 id (:data:`UNKNOWN_ID` for labels the map does not know)."""
        size = max(id2label, default=-1) + 1
        lut = np.full(size, UNKNOWN_ID, dtype=np.int32)
        for i, name in id2label.items():
            target = self.names.get(normalize_category(str(name)), UNKNOWN_CATEGORY)
            lut[i] = MPCAT40_INDEX.get(target, UNKNOWN_ID)
        return lut


def label_map_from_dict(doc: Any, where: str) -> LabelMap:
    """``{"source": str, "labels": [[model label, mpcat40 name], ...]}``, every target checked."""
    if not isinstance(doc, dict) or not isinstance(doc.get("labels"), list):
        raise PipelineError(f"{where}: expected a 'labels' list of [model label, mpcat40 name] pairs")
    names: dict[str, str] = {}
    for i, pair in enumerate(doc["labels"]):
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(p, str) for p in pair)):
            raise PipelineError(f"{where}: labels[{i}]: expected [model label, mpcat40 name], got {pair!r}")
        target = normalize_category(pair[1])
        if target != UNKNOWN_CATEGORY and target not in MPCAT40_INDEX:
            raise PipelineError(f"{where}: labels[{i}]: {pair[1]!r} is not an mpcat40 name (or 'unknown')")
        names[normalize_category(pair[0])] = target
    return LabelMap(str(doc.get("source", where)), names)


def load_label_map(path: Path | None = None) -> LabelMap:
    """The shipped ADE20K -> mpcat40 map, or a user's file with the same keys."""
    if path is None:
        text = resources.files("solnav.pipeline").joinpath("data", DEFAULT_LABEL_MAP).read_text("utf-8")
        return label_map_from_dict(tomllib.loads(text), DEFAULT_LABEL_MAP)
    return label_map_from_dict(read_toml(path, "label map"), str(path))


def ade20k_labels() -> list[str]:
    """The shipped map's model labels in ADE20K id order (a test model's ``id2label``)."""
    text = resources.files("solnav.pipeline").joinpath("data", DEFAULT_LABEL_MAP).read_text("utf-8")
    return [pair[0] for pair in tomllib.loads(text)["labels"]]


def _one_line(exc: BaseException) -> str:
    """The first line of an error (transformers' offline errors run to a paragraph)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


class Segmenter:
    """A segmentation model and its processor, returning mpcat40 ids per pixel for batches of frames."""

    def __init__(
        self, model: Any, processor: Any, label_map: LabelMap, device: str = "cpu", batch_size: int = 8
    ):
        self.device = _device(device)
        self.model = model.to(self.device).eval()
        self.processor = processor
        self.batch_size = batch_size
        id2label = {int(k): v for k, v in (model.config.id2label or {}).items()}
        self.lut = label_map.lut(id2label)

    @classmethod
    def load(cls, cfg: SegmentConfig) -> Segmenter:
        """The real loading path: ``from_pretrained`` of a hub id or a local directory."""
        try:
            from transformers import (
                AutoImageProcessor,
                AutoModelForSemanticSegmentation,
                AutoModelForUniversalSegmentation,
            )
        except ImportError:
            raise SetupError(
                "segment.model: needs transformers and torch (pip install solnav-pipeline[segment])"
            ) from None
        try:
            processor = AutoImageProcessor.from_pretrained(cfg.model)
            try:
                model = AutoModelForSemanticSegmentation.from_pretrained(cfg.model)
            except ValueError:  # Mask2Former / MaskFormer / OneFormer register as universal segmentation
                model = AutoModelForUniversalSegmentation.from_pretrained(cfg.model)
        except (OSError, ValueError) as exc:
            raise SetupError(f"segment.model: cannot load {cfg.model!r}: {_one_line(exc)}") from None
        return cls(model, processor, load_label_map(cfg.label_map), cfg.device, cfg.batch_size)

    def __call__(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """mpcat40 ids (int32, HxW) for each RGB uint8 HxWx3 frame, in batches of ``batch_size``."""
        out: list[np.ndarray] = []
        for i in range(0, len(frames), self.batch_size):
            out += self._batch(frames[i : i + self.batch_size])
        return out

    def _batch(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        import torch

        inputs = self.processor(images=list(frames), return_tensors="pt").to(self.device)
        with torch.inference_mode():
            outputs = self.model(**inputs)
            logits = getattr(outputs, "logits", None)
            if logits is not None and logits.ndim == 4:  # per-pixel class scores (SegFormer, UperNet, ...)
                labels = [m.numpy() for m in logits.argmax(dim=1).to("cpu")]
                maps = [_nearest(m, f.shape[:2]) for m, f in zip(labels, frames)]
            else:  # mask classification (Mask2Former, MaskFormer, OneFormer): the processor's rule
                sizes = [tuple(f.shape[:2]) for f in frames]
                out = self.processor.post_process_semantic_segmentation(outputs, target_sizes=sizes)
                maps = [m.to("cpu").numpy() for m in out]
        return [self._mpcat40(m) for m in maps]

    def _mpcat40(self, ids: np.ndarray) -> np.ndarray:
        ids = ids.astype(np.int64)
        known = (ids >= 0) & (ids < len(self.lut))
        return np.where(known, self.lut[np.where(known, ids, 0)], UNKNOWN_ID).astype(np.int32)


def _nearest(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A label map resized to the frame by pixel centres (nearest). Taking the argmax at the model's
    output resolution and resizing the labels costs a fraction of upsampling every class's logits to the
    frame first (``post_process_semantic_segmentation``'s bilinear rule; 150 ADE20K channels at 640x480
    cost more than the model on a CPU); the two differ only along region borders."""
    h, w = labels.shape
    rows = ((np.arange(size[0]) + 0.5) * h / size[0]).astype(np.int64)
    cols = ((np.arange(size[1]) + 0.5) * w / size[1]).astype(np.int64)
    return labels[rows[:, None], cols[None, :]]


def model_source(model: str) -> str:
    """The spec's ``semantic_source`` of a model: ``model:<hub id>``, a local directory by its name
    (published files hold no local path)."""
    path = Path(model)
    return f"model:{path.name if path.is_dir() else model}"


class SegmentedSimulator:
    """A simulator whose frames get their semantics from a segmentation model run on the rendered RGB,
    as on a robot (eval with ``eval.segment``); everything else is the wrapped simulator's."""

    def __init__(self, sim: Any, segmenter: Segmenter) -> None:
        self._sim = sim
        self._segmenter = segmenter

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sim, name)

    def render(self) -> Any:
        obs = self._sim.render()
        return dataclasses.replace(obs, semantic=self._segmenter([obs.rgb])[0], semantic_table=MPCAT40)


_CACHE: dict[str, Segmenter] = {}


def cached_segmenter(cfg: SegmentConfig) -> Segmenter:
    """One loaded model per worker process and config (convert's shards reuse it)."""
    from solnav.pipeline.config import config_hash

    key = config_hash(cfg)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = Segmenter.load(cfg)
    return _CACHE[key]
