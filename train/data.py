"""Training data: samples (+ frames) shards -> prompt text -> token ids, with a structure-aware truncation.

- Samples shards are read through ``datasets`` (Arrow, memory-mapped), so a large corpus is not held in
  Python objects; the columns this stage needs are validated at the door (``shards.validate_schema``).
- A sample's text follows the corpus reader's one rule (:meth:`solnav.pipeline.corpus.Corpus.prompt`): the
  stored ``prompt`` when the corpus was written with the prompt config training asks for, otherwise
  rendered from the frames shards with that config and the row's recorded noise, so an augmented corpus
  trains on its noisy and paraphrased rows whatever the layout. ``train.noise`` adds training-time noise
  to rows that record none (optionally fresh every epoch).
- Truncation (:class:`PromptEncoder`) never cuts the instruction or the current grid: whole history blocks
  go, oldest first, until the prompt fits; a prompt whose instruction + current grid alone do not fit is an
  error naming the sample.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from solnav.pipeline.corpus import Corpus, FrameStore, check_labels
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import CHUNK_SIZE
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig, render_inputs, replace_part
from solnav.pipeline.policy.encoding import PromptEncoder, TruncationStats
from solnav.pipeline.policy.model import IGNORE_INDEX
from solnav.pipeline.shards import SAMPLES_SCHEMA, num_rows, open_shard, validate_schema

# --- samples ---------------------------------------------------------------------------------------

SAMPLE_COLUMNS = (
    "sample_id",
    "episode_id",
    "instruction",
    "step",
    "actions",
    "frames_key",
    "prompt",
    "prompt_style",
)
NOISE_COLUMNS = {"noise": "{}", "noise_seed": -1}
"""Augment's provenance columns a sample's text depends on, and their values on a clean row."""
CORPUS_COLUMN = "_corpus"
"""Index of the corpus (``train.data`` entry) a training row came from."""
_SAMPLE_NEEDED = pa.schema([SAMPLES_SCHEMA.field(c) for c in SAMPLE_COLUMNS])


def open_corpora(data_dirs: Sequence[Path]) -> list[Corpus]:
    """The ``train.data`` directories as corpora; their observation specs must agree (the prompt aside:
    training may re-render it)."""
    corpora = []
    for d in data_dirs:
        if not Path(d).is_dir():
            raise PipelineError(f"train.data: {d} is not a directory (a convert or augment output)")
        corpora.append(Corpus.open(d))
    first = next((c for c in corpora if c.spec is not None), None)
    for c in corpora:
        if first is None or c.spec is None or c is first:
            continue
        diff = [d for d in first.spec.differences(c.spec) if not d[0].startswith("prompt.")]
        if diff:
            key, a, b = diff[0]
            raise PipelineError(
                f"train.data: {c.root} has observation spec {key}={b!r}, {first.root} has {a!r}; "
                "a model trains on one observation spec"
            )
    return corpora


def load_samples(corpora: Sequence[Corpus], split: str, cache_dir: Path | None = None) -> Any:
    """The ``split`` samples of every corpus as one ``datasets.Dataset`` (validated columns only, plus
    the noise columns (clean values where a corpus has none) and :data:`CORPUS_COLUMN`)."""
    import datasets

    datasets.disable_progress_bars()
    parts = []
    for k, corpus in enumerate(corpora):
        files = corpus.sample_files(split)
        for f in files:
            validate_schema(open_shard(f).schema_arrow, _SAMPLE_NEEDED, f)
            check_labels(f)
        if not files or corpus.num_samples(split) == 0:
            continue
        noisy = corpus.has_columns(split, list(NOISE_COLUMNS))
        ds = datasets.load_dataset(
            "parquet",
            data_files={split: [str(f) for f in files if num_rows(f)]},  # datasets refuses 0-row files
            split=split,
            columns=list(SAMPLE_COLUMNS) + (list(NOISE_COLUMNS) if noisy else []),
            cache_dir=str(cache_dir) if cache_dir else None,
        )
        if not noisy:
            for name, value in NOISE_COLUMNS.items():
                ds = ds.add_column(name, [value] * len(ds))
        parts.append(ds.add_column(CORPUS_COLUMN, [k] * len(ds)))
    if not parts:
        dirs = ", ".join(str(c.root / "samples") for c in corpora)
        raise PipelineError(f"train: split {split!r} is empty: no samples/{split}-*.parquet rows in {dirs}")
    return parts[0] if len(parts) == 1 else datasets.concatenate_datasets(parts)


def held_out_keys(keys: Sequence[str], holdout: float, where: str) -> set[str]:
    """The ``holdout`` fraction (0 < h < 1) or count (h >= 1) of the distinct ``keys`` (trajectories)
    chosen by a hash of each key: the same set whatever the row order, seed or other splits, so a
    selection split stays fixed across runs and its rest can be reported as disjoint from it."""
    distinct = sorted(set(keys))
    n = len(distinct)
    k = round(holdout * n) if holdout < 1 else int(holdout)
    if holdout >= 1 and holdout != int(holdout):
        raise PipelineError(f"{where}: a count must be a whole number, got {holdout}")
    if not 1 <= k < n:
        raise PipelineError(
            f"{where}: holding out {holdout} of {n} episodes leaves {n - k} and holds out {k}; "
            "both parts need at least one"
        )
    ranked = sorted(distinct, key=lambda key: hashlib.sha256(f"solnav-selection:{key}".encode()).hexdigest())
    return set(ranked[:k])


def split_by_keys(ds: Any, held: set[str]) -> tuple[Any, Any]:
    """``(held-out rows, the rest)`` of a samples dataset, by their ``frames_key`` (a trajectory: the
    episodes that share a path share its frames, so they are held out together)."""
    keys = ds.data.column("frames_key").to_pylist()
    inside = [i for i, key in enumerate(keys) if key in held]
    outside = [i for i, key in enumerate(keys) if key not in held]
    return ds.select(inside).flatten_indices(), ds.select(outside).flatten_indices()


def labels_of(ds: Any) -> np.ndarray:
    """(N, CHUNK_SIZE) int64 action chunks of a samples dataset."""
    flat = pc.list_flatten(ds.data.column("actions")).to_numpy(zero_copy_only=False)
    return flat.astype(np.int64).reshape(-1, CHUNK_SIZE)


# --- the dataset Trainer iterates --------------------------------------------------------------------


class PromptDataset(torch.utils.data.Dataset):
    """Index -> ``{"input_ids", "labels"}``; a sample's text comes from :meth:`Corpus.prompt` (stored
    prompt, or rendered from frames with the row's recorded noise).

    ``noise`` (``train.noise``) draws training-time noise on rows that record none; ``set_epoch``
    changes its seed when ``fresh_noise`` is on (Trainer calls it each epoch through ``EpochCallback``).
    ``part_dropout`` blanks a prompt part with its probability, drawn per sample and epoch.
    ``aux_previous`` appends the actions taken at steps t-1 .. t-k to the labels (-100 before the
    episode start), the targets of the auxiliary heads."""

    def __init__(
        self,
        samples: Any,
        encoder: PromptEncoder | None,
        *,
        corpora: Sequence[Corpus],
        prompt: PromptConfig,
        stores: Sequence[FrameStore | None],
        noise: NoiseConfig | None = None,
        noise_seed: int = 0,
        fresh_noise: bool = False,
        part_dropout: dict[str, float] | None = None,
        aux_previous: int = 0,
    ) -> None:
        self.samples = samples
        self.encoder = encoder
        self.corpora = list(corpora)
        self.prompt = prompt
        self.stores = list(stores)
        self.noise = noise
        self.noise_seed = int(noise_seed)
        self.fresh_noise = fresh_noise
        self.part_dropout = dict(part_dropout or {})
        self.epoch = 0
        self.chunks = labels_of(samples)
        """(N, CHUNK_SIZE) action chunks, the heads' targets."""
        self.labels = self.chunks
        if aux_previous:
            self.labels = np.concatenate([self.chunks, self._previous(aux_previous)], axis=1)

    def _previous(self, k: int) -> np.ndarray:
        """(N, k) actions at steps t-1 .. t-k of every sample (``IGNORE_INDEX`` before the start)."""
        cols = self.samples.data
        keys, steps = cols.column("frames_key").to_pylist(), cols.column("step").to_pylist()
        which = cols.column(CORPUS_COLUMN).to_pylist()
        out = np.full((len(keys), k), IGNORE_INDEX, dtype=np.int64)
        for i, (key, t, c) in enumerate(zip(keys, steps, which, strict=True)):
            store = self.stores[c]
            if store is None:
                raise PipelineError("train.aux_previous: needs the corpus frames shards")
            before = [t - j for j in range(1, k + 1) if t - j >= 0]
            out[i, : len(before)] = store.actions(key, before)
        return out

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _dropped(self, sample_id: str) -> list[str]:
        """The parts this sample's prompt shows blanked this epoch."""
        if not self.part_dropout:
            return []
        rng = np.random.default_rng([self.noise_seed, zlib.crc32(sample_id.encode()), self.epoch, 17])
        return [part for part, rate in self.part_dropout.items() if rng.random() < rate]

    def text(self, i: int) -> str:
        row = self.samples[int(i)]
        k = int(row[CORPUS_COLUMN])
        corpus, store = self.corpora[k], self.stores[k]
        noise: tuple[NoiseConfig, int] | bool = True
        if self.noise is not None and row["noise"] == NOISE_COLUMNS["noise"]:
            seed = self.noise_seed + zlib.crc32(row["sample_id"].encode())
            if self.fresh_noise:
                seed += 1_000_003 * self.epoch
            noise = (self.noise, seed)
        drop = self._dropped(row["sample_id"])
        if store is None:
            return row["prompt"]
        if noise is True and not drop:
            return corpus.prompt(row, self.prompt, store)
        inputs = corpus.inputs(row, self.prompt, store, noise=noise)
        for part in drop:
            inputs = replace_part(inputs, part, self.prompt)
        return render_inputs(inputs, self.prompt)

    def __getitem__(self, i: int) -> dict[str, Any]:
        assert self.encoder is not None
        ids, _ = self.encoder.encode(self.text(i), self.samples[int(i)]["sample_id"])
        return {"input_ids": ids, "labels": self.labels[int(i)].tolist()}

    def length_report(self, limit: int = 0, seed: int = 0) -> dict[str, Any]:
        """Tokens per prompt and truncation counts over all samples (or ``limit`` drawn at random),
        computed before training; raises on a prompt that cannot fit."""
        assert self.encoder is not None
        idx = np.arange(len(self))
        if limit and limit < len(idx):
            idx = np.sort(np.random.default_rng(seed).choice(idx, size=limit, replace=False))
        stats = TruncationStats()
        for i in idx:
            self.encoder.encode(self.text(int(i)), self.samples[int(i)]["sample_id"], stats)
        return {"measured": int(len(idx)), "of": len(self), **stats.summary()}
