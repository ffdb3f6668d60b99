"""The one read side of a corpus: a convert or augment output directory (or another tool's shards that
follow the documented schema).

Augment, train, eval's offline scoring, inspect and predict all read through :class:`Corpus`:

- ``Corpus.open(dir)`` validates the shards' schemas at the door and reads ``manifest.json`` and its
  :class:`~solnav.pipeline.spec.ObservationSpec` (a corpus without a manifest has ``spec = None``);
- ``splits``, ``samples(split, columns)``, ``sample_groups(file)`` read samples;
- ``frames()`` gives a :class:`FrameStore`: grids by ``(frames_key, step)`` and the action taken there;
- ``prompt(row, cfg)`` is the one rule for a sample's text: the stored prompt when the corpus's stored
  prompt config equals the wanted one, otherwise rendered from the frames with the row's recorded noise
  (``noise`` JSON + ``noise_seed``) applied.

Join keys: a sample's *current* frame is ``frames`` row ``(frames_key, step)``; the frames its prompt
shows are ``(frames_key, frame_steps[i])``. Joining on ``frames_key`` alone fans out to every step of the
trajectory.

It is also the one write side: the layout names (:data:`MANIFEST`, :data:`CARD`, :data:`SAMPLES`,
:data:`FRAMES`, :func:`shard_path`) and :class:`CorpusWriter`, which every stage that writes a corpus
(convert, augment) uses for a unit's shards, their abort and their completion record, and
:func:`manifest_core` / :func:`publish` for the manifest every corpus starts with and the order its last
files appear in (the card, then the manifest: a manifest on disk means the corpus is whole).
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from solnav.pipeline.config import from_dict
from solnav.pipeline.errors import PipelineError, naming
from solnav.pipeline.framestore import FrameStore, frame_resolutions
from solnav.pipeline.jsonio import loads, read_json
from solnav.pipeline.obs.actions import CHUNK_SIZE, NUM_ACTIONS
from solnav.pipeline.obs.noise import NoiseConfig, apply_noise
from solnav.pipeline.obs.prompt import (
    PromptConfig,
    PromptInputs,
    PromptTemplate,
    action_steps,
    frame_steps,
    prompt_config_from_dict,
    prompt_inputs,
    prompt_template,
    render_inputs,
    shown_frames,
)
from solnav.pipeline.shards import (
    SAMPLES_SCHEMA,
    SCHEMA_VERSION,
    TMP_MARK,
    ShardInfo,
    ShardWriter,
    WriterOptions,
    num_rows,
    open_shard,
    read_table,
    sha256_file,
    shard_files,
    shard_name,
    validate_schema,
    write_json_atomic,
    write_text_atomic,
)
from solnav.pipeline.spec import ObservationSpec, spec_of_manifest
from solnav.pipeline.stage import BatchStage, has_records, load_valid_record, package_version, write_record

__all__ = [
    "CARD",
    "FRAMES",
    "MANIFEST",
    "SAMPLES",
    "Corpus",
    "CorpusShard",
    "CorpusStage",
    "CorpusWriter",
    "FrameStore",
    "frame_resolutions",
]

MANIFEST = "manifest.json"
"""Written last by every stage that writes a corpus: its presence means the corpus is whole."""
CARD = "README.md"
"""The dataset card (Hub metadata + how the corpus was made), written just before the manifest."""
SAMPLES = "samples"
FRAMES = "frames"
"""The two shard folders: one row per (instruction, step); one row per rendered step."""

NO_NOISE = "{}"
SHARD_NAME = re.compile(r"^(?P<split>.+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.parquet$")


def shard_split(path: Path) -> str:
    """The split a shard file belongs to, from its HF-style name."""
    m = SHARD_NAME.match(Path(path).name)
    if m is None:
        raise PipelineError(f"{path}: shard name must be '{{split}}-NNNNN-of-NNNNN.parquet'")
    return m["split"]


def row_noise(row: dict[str, Any], where: str) -> tuple[NoiseConfig, int] | None:
    """The noise recorded on a sample row (augment's ``noise`` / ``noise_seed``), or None."""
    text = row.get("noise")
    if text is None or text == NO_NOISE:
        return None
    doc = loads(text, f"{where}: sample {row.get('sample_id')}: field 'noise'")
    if not isinstance(doc, dict):
        raise PipelineError(f"{where}: sample {row.get('sample_id')}: field 'noise': expected a JSON object")
    cfg = from_dict(NoiseConfig, doc, f"{where}: sample {row.get('sample_id')}: noise")
    seed = row.get("noise_seed")
    if not isinstance(seed, int) or seed < 0:
        raise PipelineError(f"{where}: sample {row.get('sample_id')}: field 'noise_seed': got {seed!r}")
    return (cfg, seed) if cfg.active else None


def check_labels(path: Path) -> None:
    """Every sample has a chunk of exactly CHUNK_SIZE action ids in 0..NUM_ACTIONS-1."""
    col = read_table(path, columns=["actions"]).column("actions")
    if col.null_count:
        raise PipelineError(f"{path}: field 'actions': {col.null_count} sample(s) without labels")
    lengths = pc.list_value_length(col)
    if len(col) and (pc.min(lengths).as_py() != CHUNK_SIZE or pc.max(lengths).as_py() != CHUNK_SIZE):
        raise PipelineError(f"{path}: field 'actions': expected {CHUNK_SIZE} action ids per sample")
    flat = pc.list_flatten(col)
    if flat.null_count:
        raise PipelineError(f"{path}: field 'actions': null action id")
    if len(flat) and (pc.min(flat).as_py() < 0 or pc.max(flat).as_py() >= NUM_ACTIONS):
        raise PipelineError(f"{path}: field 'actions': action id outside 0..{NUM_ACTIONS - 1}")


class Corpus:
    """A corpus directory: ``samples/`` (+ ``frames/``) shards, ``manifest.json`` and its spec."""

    def __init__(self, root: Path, manifest: dict[str, Any] | None, spec: ObservationSpec | None) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.spec = spec
        self._stores: dict[tuple[tuple[str, ...], tuple[int, ...], int], FrameStore] = {}

    @classmethod
    def open(cls, path: str | Path) -> Corpus:
        """Open and validate a corpus directory (samples schemas checked at the door, spec read)."""
        root = Path(path)
        if not root.is_dir():
            raise PipelineError(f"{root}: not a directory (a convert or augment output)")
        files = shard_files(root, "samples")
        if not files:
            raise PipelineError(f"{root}/samples: no samples shards ('{{split}}-NNNNN-of-NNNNN.parquet')")
        for f in files:
            shard_split(f)
            validate_schema(open_shard(f).schema_arrow, SAMPLES_SCHEMA, f)
        manifest = load_manifest_json(root) if (root / MANIFEST).is_file() else None
        return cls(root, manifest, spec_of_manifest(manifest, str(root / MANIFEST)))

    # --- metadata ---

    @property
    def stage(self) -> str | None:
        """The stage that wrote the corpus (``convert`` / ``augment``), None for another tool's."""
        return (self.manifest or {}).get("stage")

    @property
    def splits(self) -> list[str]:
        """Splits with samples shards, sorted."""
        return sorted({shard_split(f) for f in shard_files(self.root, "samples")})

    @property
    def prompt_config(self) -> PromptConfig | None:
        """The config the stored prompts were rendered with (the spec's, else the manifest's)."""
        if self.spec is not None:
            return self.spec.prompt
        doc = ((self.manifest or {}).get("config") or {}).get("prompt")
        if isinstance(doc, dict):
            return prompt_config_from_dict(doc, f"{self.root / MANIFEST}: config.prompt")
        return None

    def sample_files(self, split: str) -> list[Path]:
        return shard_files(self.root, "samples", split)

    def frame_files(self, split: str | None = None) -> list[Path]:
        return shard_files(self.root, "frames", split)

    def num_samples(self, split: str) -> int:
        return sum(num_rows(f) for f in self.sample_files(split))

    def has_columns(self, split: str, columns: Sequence[str]) -> bool:
        """Whether every samples shard of ``split`` has ``columns`` (augment adds noise columns)."""
        return all(
            all(c in open_shard(f).schema_arrow.names for c in columns) for f in self.sample_files(split)
        )

    # --- samples ---

    def samples(self, split: str, columns: Sequence[str] | None = None, limit: int = 0) -> list[dict]:
        """Rows of a split (all shards, in file order), as dicts; ``limit`` > 0 stops after that many."""
        files = self.sample_files(split)
        if not files:
            raise PipelineError(f"{self.root}/samples: no shards for split {split!r} (splits: {self.splits})")
        rows: list[dict[str, Any]] = []
        for f in files:
            for group in self.sample_groups(f, columns):
                rows += group
                if limit and len(rows) >= limit:
                    return rows[:limit]
        return rows

    def sample_groups(self, path: Path, columns: Sequence[str] | None = None) -> Iterator[list[dict]]:
        """Rows of one samples shard in runs of the same ``frames_key``, a row group at a time (convert
        writes one per trajectory), so memory stays bounded by a row group whatever the shard size."""
        pf = open_shard(path, SAMPLES_SCHEMA)
        cols = list(columns) if columns else None
        pending: list[dict[str, Any]] = []
        for i in range(pf.metadata.num_row_groups):
            with naming(path, "read"):
                group = pf.read_row_group(i, columns=cols).to_pylist()
            for row in group:
                if pending and row.get("frames_key") != pending[0].get("frames_key"):
                    yield pending
                    pending = []
                pending.append(row)
        if pending:
            yield pending

    # --- frames and prompts ---

    def find_sample(self, sample_id: str) -> dict[str, Any] | None:
        """One sample row by id (``train/12/0``), or None."""
        for split in self.splits:
            if not sample_id.startswith(f"{split}/"):
                continue
            for f in self.sample_files(split):
                t = read_table(f, filters=[("sample_id", "==", sample_id)])
                if t.num_rows:
                    return t.to_pylist()[0]
        return None

    def frame_row(self, split: str, key: str, step: int, columns: Sequence[str]) -> dict[str, Any] | None:
        """Columns of the frames row ``(key, step)`` (its pose, its action), or None."""
        filters = [("frames_key", "==", key), ("step", "==", int(step))]
        for f in self.frame_files(split):
            t = read_table(f, columns=list(columns), filters=filters)
            if t.num_rows:
                return t.to_pylist()[0]
        return None

    def frames(
        self, resolutions: Sequence[int], splits: Sequence[str] | None = None, max_shards: int = 0
    ) -> FrameStore:
        """A frame store over the frames shards of ``splits`` (default: all), holding ``resolutions``."""
        key = (tuple(splits or ()), tuple(sorted(set(resolutions))), max_shards)
        if key not in self._stores:
            files = [f for s in splits for f in self.frame_files(s)] if splits else self.frame_files()
            if not files:
                which = f"splits {list(splits)}" if splits else "any split"
                raise PipelineError(
                    f"{self.root}/frames: no frames shards for {which}; rendering prompts needs them"
                )
            self._stores[key] = FrameStore(files, resolutions, max_shards)
        return self._stores[key]

    def stored_matches(self, cfg: PromptConfig) -> bool:
        """Whether the stored prompts are what ``cfg`` renders (the corpus records exactly this config)."""
        return self.prompt_config == cfg

    def needs_frames(
        self, cfg: PromptConfig, splits: Sequence[str] = (), rows: Sequence[dict[str, Any]] | None = None
    ) -> bool:
        """The one rule for whether texts for ``cfg`` must be rendered from frames: the stored prompts
        follow another config, or some samples (of ``rows``, else of ``splits``) were stored without a
        prompt (``--no-prompt``)."""
        if not self.stored_matches(cfg):
            return True
        if rows is not None:
            return any(r.get("prompt") is None for r in rows)
        return any(_null_prompts(f) for s in splits for f in self.sample_files(s) if num_rows(f))

    def prompt_frames(
        self, cfg: PromptConfig, splits: Sequence[str], rows: Sequence[dict[str, Any]] | None = None
    ) -> FrameStore | None:
        """The frames :meth:`prompt` renders from, when :meth:`needs_frames` says they are needed."""
        if not self.needs_frames(cfg, splits, rows):
            return None
        return self.frames(sorted(cfg.resolutions()), [s for s in splits if self.frame_files(s)])

    def prompt(
        self, row: dict[str, Any], cfg: PromptConfig, store: FrameStore | None = None, *, render: bool = False
    ) -> str:
        """The text of a sample for prompt config ``cfg``: the stored prompt if it is what ``cfg``
        renders (and ``render`` is off), else rendered from the frames with the row's noise."""
        stored = row.get("prompt")
        same_style = row.get("prompt_style", cfg.style) == cfg.style
        if not render and stored is not None and same_style and self.stored_matches(cfg):
            return stored
        return self.render(row, cfg, store)

    def inputs(
        self,
        row: dict[str, Any],
        cfg: PromptConfig,
        store: FrameStore | None = None,
        *,
        instruction: str | None = None,
        noise: tuple[NoiseConfig, int] | None | bool = True,
    ) -> PromptInputs:
        """What a sample's prompt shows: the frames ``cfg`` shows at the row's step, the actions before
        it, the row's instruction (or ``instruction``) and noise (the row's recorded noise when ``noise``
        is True, none when False or None, else the given ``(config, seed)``)."""
        store = store or self.frames(cfg.resolutions(), [_split_of(row)])
        key, step = row["frames_key"], int(row["step"])
        frames = [store.frame(key, s) for s in frame_steps(step, cfg)]
        drawn = row_noise(row, str(self.root)) if noise is True else (noise or None)
        if drawn is not None:
            frames = apply_noise(shown_frames(frames, cfg), drawn[0], drawn[1])
        actions = store.actions(key, action_steps(step, cfg)) if cfg.prev_actions else None
        text = row["instruction"] if instruction is None else instruction
        return prompt_inputs(frames, text, cfg, actions)

    def render(
        self,
        row: dict[str, Any],
        cfg: PromptConfig,
        store: FrameStore | None = None,
        *,
        instruction: str | None = None,
        noise: tuple[NoiseConfig, int] | None | bool = True,
    ) -> str:
        """Render a sample's prompt from the frames (:meth:`inputs`)."""
        return render_inputs(self.inputs(row, cfg, store, instruction=instruction, noise=noise), cfg)

    def template(
        self, row: dict[str, Any], cfg: PromptConfig, store: FrameStore | None = None
    ) -> PromptTemplate:
        """The row's clean prompt with a hole for the instruction (shared by its paraphrases)."""
        inputs = self.inputs(row, cfg, store, noise=False)
        return prompt_template(list(inputs.frames), cfg, inputs.actions)


def _null_prompts(path: Path) -> int:
    return read_table(path, columns=["prompt"]).column("prompt").null_count


def _split_of(row: dict[str, Any]) -> str:
    split = row.get("split")
    if split:
        return str(split)
    return str(row["frames_key"]).split("/", 1)[0]


# --- the write side ----------------------------------------------------------------------------------


def shard_path(kind: str, split: str, index: int, count: int) -> str:
    """A shard's path inside a corpus: ``samples/train-00000-of-00002.parquet``."""
    return f"{kind}/{shard_name(split, index, count)}"


@dataclass(frozen=True)
class CorpusShard:
    """One unit of a corpus-writing stage that fills shard ``index`` of ``count`` of a split (convert,
    dagger): its name, its completion record's id and the paths of its shards."""

    out: Path
    split: str
    index: int
    count: int

    @property
    def shard_id(self) -> str:
        return shard_name(self.split, self.index, self.count).removesuffix(".parquet")

    @property
    def unit_id(self) -> str:
        return self.shard_id

    def path(self, kind: str) -> str:
        """The path of this unit's ``kind`` shard inside the corpus (``samples/train-00000-of-00002...``)."""
        return shard_path(kind, self.split, self.index, self.count)


def load_manifest_json(out_dir: Path) -> dict[str, Any]:
    p = Path(out_dir) / MANIFEST
    if not p.is_file():
        raise PipelineError(f"{out_dir}: no {MANIFEST} (not a finished pipeline output)")
    doc = read_json(p)
    if not isinstance(doc, dict):
        raise PipelineError(f"{p}: expected a JSON object")
    return doc


class CorpusWriter:
    """One unit's shards of a corpus, published together.

    ``open`` starts a shard (written under a temporary name); any exception inside the ``with`` block
    aborts every open shard, so a failed unit leaves nothing under a final name. ``close`` publishes them in
    the order they were opened and ``record`` then writes the unit's completion record: files first,
    record last, so a record that validates proves the unit."""

    def __init__(self, out: Path, unit_id: str, job_hash: str, options: WriterOptions) -> None:
        self.out, self.unit_id, self.job_hash, self.options = Path(out), unit_id, job_hash, options
        self._writers: list[ShardWriter] = []
        self._infos: list[ShardInfo] = []

    def __enter__(self) -> CorpusWriter:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if kind is not None:
            for w in self._writers:
                w.abort()

    def open(self, rel: str, schema: pa.Schema) -> ShardWriter:
        writer = ShardWriter(self.out, rel, schema, self.options)
        self._writers.append(writer)
        return writer

    def link(self, rel: str, source: Path) -> ShardInfo:
        """Pass a shard through unchanged: a hard link where the filesystem allows, else a copy; atomic."""
        dest = self.out / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}{TMP_MARK}{os.getpid()}")
        tmp.unlink(missing_ok=True)
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)
        os.replace(tmp, dest)
        meta = open_shard(dest).metadata
        info = ShardInfo(rel, meta.num_rows, dest.stat().st_size, sha256_file(dest), meta.num_row_groups)
        self._infos.append(info)
        return info

    def close(self) -> list[ShardInfo]:
        """Publish every opened shard (in order); returns what the record will list."""
        self._infos += [w.close() for w in self._writers]
        self._writers = []
        return self._infos

    def record(self, extra: dict[str, Any]) -> None:
        write_record(self.out, self.unit_id, self.job_hash, self._infos, extra)


def unit_records(out: Path, unit_ids: Sequence[str], job_hash: str, stage: str) -> list[dict[str, Any]]:
    """The completion records of a finished run's units (every one must be there: the skeleton only
    finishes a run whose units are all done)."""
    records = []
    for uid in unit_ids:
        rec = load_valid_record(out, uid, job_hash, verify_hash=False)
        if rec is None:
            raise PipelineError(f"{out}: shard {uid} has no valid completion record after {stage}")
        records.append(rec)
    return records


SHARD_KEYS = ("path", "rows", "bytes", "sha256", "row_groups")
"""What a manifest lists of every shard (what ``pipeline push`` and a reader verify)."""


def manifest_core(
    stage: BatchStage, records: Sequence[dict[str, Any]], spec: ObservationSpec | None
) -> dict[str, Any]:
    """The part of every corpus manifest that is the same for every stage: who wrote it, from what
    config and inputs, the spec, and its shards (from the units' records)."""
    shards = [{k: f[k] for k in SHARD_KEYS} for rec in records for f in rec["files"]]
    return {
        "stage": stage.name,
        "package_version": package_version(),
        "config": stage.stored,
        "config_hash": stage.job_hash,
        **({} if spec is None else {"observation_spec": spec.to_dict()}),
        "inputs_sha256": stage.inputs_hash or "",
        "inputs": stage.input_entries,
        "shards": shards,
    }


def publish(out: Path, manifest: dict[str, Any], card: Callable[[dict[str, Any]], str]) -> dict[str, Any]:
    """Write the card, then the manifest (a manifest on disk means the whole corpus is done; a run killed
    in between leaves no manifest, and its rerun writes both). Returns the manifest as published."""
    manifest = {"schema_version": SCHEMA_VERSION, **manifest}
    write_text_atomic(Path(out) / CARD, card(manifest))
    write_json_atomic(Path(out) / MANIFEST, manifest)
    return manifest


class CorpusStage(BatchStage):
    """A batch stage whose output is a corpus (convert, augment): its results are the manifest or any
    record, and a manifest bound to this job and these inputs is a finished output."""

    input_entries: list[dict[str, Any]]
    """The inputs as the manifest lists them (portable path, kind, bytes, sha256)."""

    def has_results(self) -> bool:
        return has_records(self.out, (MANIFEST,))

    def skip_reasons_if_empty(self, plan: Sequence[Any]) -> list[str] | None:
        """The skip reasons of every episode the units accounted for when no unit wrote a frame (the
        job made no corpus: :meth:`BatchStage.nothing_made` words it), else None."""
        records = [load_valid_record(self.out, u.unit_id, self.job_hash, verify_hash=False) for u in plan]
        if any(r is None or r["frames"] for r in records):
            return None
        return [str(a.get("reason")) for r in records if r for a in r["episodes"]]

    def finished_manifest(self) -> dict[str, Any] | None:
        """The manifest of a finished output of this job, else None (work the rest)."""
        if not (self.out / MANIFEST).is_file():
            return None
        manifest = load_manifest_json(self.out)
        if manifest.get("config_hash") != self.job_hash:
            return None
        if self.inputs_hash is not None and manifest.get("inputs_sha256") != self.inputs_hash:
            return None
        return manifest
