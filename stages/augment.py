"""``pipeline run augment``: instruction paraphrases and observation-noise copies of a samples corpus.

The paper widens the instruction distribution with LLM paraphrases and trains with random text masking
and replacement so the policy tolerates segmentation errors. This stage does both on ``samples/`` +
``frames/`` shards written by convert (or any tool that follows docs/contracts.md):

1. Validate every input shard's schema at the door (missing / mistyped columns are named).
2. Paraphrase each *unique* instruction of the augmented splits K times (``stages.paraphrase``: backend,
   cache, validation). A failure keeps the original and is counted.
3. Per input samples shard, write an output shard of the same name: every original row, one row per
   accepted variant (prompt re-rendered from the original's frames and actions), and ``noise_copies``
   noisy copies of each clean row (grids noised with :func:`pipeline.obs.noise.apply_noise`, prompt
   re-rendered). Frames shards are copied unchanged (the noise lives in the prompt and is reproducible
   from the ``noise`` + ``noise_seed`` columns).

Rows per augmented split: ``originals + paraphrased + noisy`` with ``paraphrased`` = the sum over samples
of their instruction's accepted variants and ``noisy = noise_copies x (originals + paraphrased)``
(``x originals`` with ``noise_variants = false``); manifest.json stores the counts and the formula.
Shards are published atomically with completion records, so a rerun redoes only what is missing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import (
    MANIFEST,
    Corpus,
    CorpusStage,
    CorpusWriter,
    FrameStore,
    check_labels,
    manifest_core,
    publish,
    shard_split,
    unit_records,
)
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import digest_of, fingerprints
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.portable import portable_name, public
from solnav.pipeline.shards import (
    SAMPLES_SCHEMA,
    SCHEMA_VERSION,
    TIMED_INSTRUCTION,
    WriterOptions,
    frames_schema,
    num_rows,
    open_shard,
    read_table,
    shard_files,
    validate_schema,
    with_timed_instruction,
    write_json_atomic,
)
from solnav.pipeline.spec import ObservationSpec
from solnav.pipeline.stage import STATE_DIR, identity_hash, load_valid_record
from solnav.stages.augment_manifest import augment_card, augment_summary, manifest_rows
from solnav.stages.augment_rows import ORIGINAL, Deriver, ShardCounts
from solnav.stages.paraphrase import ParaphraseConfig, ParaphraseOutcome, paraphrase_instructions

STAGE = "augment"
"""``noise_seed`` of a row without noise (its ``noise`` is ``{}``)."""

AUGMENTED_SAMPLES_SCHEMA = pa.schema(
    list(SAMPLES_SCHEMA)
    + [
        pa.field("source_sample_id", pa.string(), nullable=False),
        pa.field("instruction_source", pa.dictionary(pa.int32(), pa.string())),
        pa.field("noise", pa.dictionary(pa.int32(), pa.string())),
        pa.field("noise_seed", pa.int64()),
    ],
    metadata={
        "solnav.schema": "samples",
        "solnav.schema_version": str(SCHEMA_VERSION),
        "solnav.stage": STAGE,
    },
)
"""samples/ written by augment: the convert schema plus the four provenance columns."""


def _default_cache() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "solnav-pipeline" / "paraphrase.sqlite"


@dataclass
class AugmentConfig:
    """The ``[augment]`` table of a job manifest (docs/augment.md lists every key)."""

    input: Path
    """A convert output (or any dir with ``samples/`` + ``frames/`` shards of the documented schema)."""
    out: Path
    splits: list[str] = field(default_factory=lambda: ["train"])
    """Splits that get paraphrases and noise copies."""
    copy_other_splits: bool = True
    """Write the input's other splits unchanged (originals only), so ``out`` is a complete corpus."""
    noise_copies: int = 1
    """Noisy copies of every clean row (``--noise-copies``)."""
    noise_variants: bool = True
    """Noise the paraphrased rows too (else only the originals get noise copies)."""
    seed: int = 0
    """Noise seeds derive from it and each row's ``sample_id``."""
    write_prompt: bool = True
    """Store prompt text for new rows (else null: render it from frames + ``noise`` / ``noise_seed``)."""
    verify_prompts: bool = True
    """Re-render the first stored prompt of every shard and stop if it differs (wrong prompt config)."""
    prompt: PromptConfig | None = None
    """Prompt layout; default: the input manifest's ``config.prompt`` (else defaults + the rows' style)."""
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    paraphrase: ParaphraseConfig = field(default_factory=ParaphraseConfig)
    parquet: WriterOptions = field(default_factory=WriterOptions)

    def __post_init__(self) -> None:
        if self.noise_copies < 0:
            raise PipelineError(f"augment.noise_copies: must be >= 0, got {self.noise_copies}")
        if len(set(self.splits)) != len(self.splits):
            raise PipelineError(f"augment.splits: duplicate split in {self.splits}")
        if self.noise_copies and not self.noise.active:
            raise PipelineError(
                f"augment.noise_copies: {self.noise_copies} copies, but [augment.noise] sets no rate, so "
                "they would equal the originals; set rates (docs/augment.md) or noise_copies = 0"
            )


# --- input ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InputShard:
    """An input shard, and the unit of work that writes its output (augmented samples, or frames passed
    through)."""

    path: Path
    kind: str
    split: str
    rows: int = 0

    @property
    def rel(self) -> str:
        return f"{self.kind}/{self.path.name}"

    @property
    def shard_id(self) -> str:
        return self.rel.removesuffix(".parquet")

    @property
    def unit_id(self) -> str:
        return self.shard_id

    @property
    def size(self) -> int:
        """Rows to augment (frames pass through and count nothing)."""
        return self.rows if self.kind == "samples" else 0


def _input_shards(root: Path, kind: str) -> list[InputShard]:
    return [InputShard(p, kind, shard_split(p), num_rows(p)) for p in shard_files(root, kind)]


def resolve_prompt_config(cfg: AugmentConfig, corpus: Corpus, style: str | None) -> PromptConfig:
    """The prompt layout new rows are rendered with: the config's, the input corpus's, or defaults."""
    if cfg.prompt is not None:
        return cfg.prompt
    recorded = corpus.prompt_config
    if recorded is not None:
        return recorded
    return PromptConfig(style=style) if style else PromptConfig()


@dataclass(frozen=True)
class ShardTask:
    """One samples shard to augment: everything a worker process needs (picklable)."""

    shard: InputShard
    out: Path
    job_hash: str
    cfg: AugmentConfig
    prompt_cfg: PromptConfig
    corpus: Corpus
    frames: tuple[Path, ...]
    variants: dict[str, list[str]]
    source: str
    augment: bool
    retry: bool = False
    """Some of the shard's instructions got no answer (the endpoint was down): the shard is written,
    originals kept, but not recorded as done, so a rerun asks again."""


def augment_shard(task: ShardTask, tick: Any) -> dict[str, Any]:
    """Write one output samples shard and its completion record (the unit of work of every executor)."""
    resolutions = task.prompt_cfg.resolutions()
    store = FrameStore(task.frames, resolutions, max_shards=2) if task.frames else None
    deriver = Deriver(task.cfg, task.prompt_cfg, task.corpus, store, task.variants, task.source)
    shard, out, chash, augment = task.shard, task.out, task.job_hash, task.augment
    counts = ShardCounts()
    timed = TIMED_INSTRUCTION.name in open_shard(shard.path).schema_arrow.names  # an RxR-CE corpus
    schema = with_timed_instruction(AUGMENTED_SAMPLES_SCHEMA) if timed else AUGMENTED_SAMPLES_SCHEMA
    columns = SAMPLES_SCHEMA.names + ([TIMED_INSTRUCTION.name] if timed else [])
    with CorpusWriter(out, shard.shard_id, chash, deriver.cfg.parquet) as unit:
        writer = unit.open(shard.rel, schema)
        for group in task.corpus.sample_groups(shard.path, columns):
            rows: list[dict[str, Any]] = []
            for row in group:
                rows += deriver.rows(row, augment, counts, shard.path)
            writer.write(pa.Table.from_pylist(rows, schema=schema))
            tick(len(group))
        unit.close()
    extra = {
        "split": shard.split,
        "augmented": augment,
        "rows": {
            "originals": counts.originals,
            "paraphrased": counts.paraphrased,
            "noisy": counts.noisy,
            "total": counts.total,
        },
        "skipped": counts.skipped,
        "paraphrase_incomplete": task.retry,
    }
    unit.record(extra)
    return extra


@dataclass(frozen=True)
class CopyTask:
    """A frames shard passed through unchanged."""

    shard: InputShard
    out: Path
    job_hash: str


def augment_unit(task: ShardTask | CopyTask, tick: Any) -> dict[str, Any]:
    """The unit function of every executor: augment a samples shard, or pass a frames shard through."""
    if isinstance(task, CopyTask):
        _copy_shard(task.shard, task.out, task.job_hash)
        return {}
    return augment_shard(task, tick)


def _copy_shard(shard: InputShard, out: Path, chash: str) -> None:
    """Frames pass through unchanged (linked or copied, atomically), with their own record."""
    unit = CorpusWriter(out, shard.shard_id, chash, WriterOptions())
    unit.link(shard.rel, shard.path)
    unit.record({"split": shard.split, "copied_from": str(shard.path)})


# --- the stage -------------------------------------------------------------------------------------------


def _instructions(shards: Sequence[InputShard]) -> list[tuple[str, str]]:
    """(instruction, language) of every row of ``shards``, de-duplicated, in first-seen order."""
    seen: dict[str, str] = {}
    for s in shards:
        t = read_table(s.path, columns=["instruction", "language"])
        instr = t.column("instruction").to_pylist()
        lang = pc.cast(t.column("language"), pa.string()).to_pylist()
        for i, lg in zip(instr, lang, strict=True):
            if i is not None:
                seen.setdefault(i, lg or "")
    return list(seen.items())


class AugmentStage(CorpusStage):
    """Units: every samples shard of the written splits (augmented, or copied with provenance columns)
    and every frames shard (passed through). Paraphrases are made once, for all pending shards."""

    name = STAGE
    unit_label = "rows"
    unit_fn = augment_unit

    def __init__(self, cfg: AugmentConfig) -> None:
        inp, out = Path(cfg.input), Path(cfg.out)
        if not inp.is_dir():
            raise PipelineError(f"{inp}: augment.input: not a directory")
        if out.resolve() == inp.resolve():
            raise PipelineError(
                f"{out}: augment.out: must differ from augment.input (inputs are never rewritten)"
            )
        self.cfg = cfg
        self.corpus = corpus = Corpus.open(inp)
        samples = _input_shards(inp, "samples")
        for s in samples:
            check_labels(s.path)  # action chunks are copied into every derived row: refuse bad ids here
        found = sorted({s.split for s in samples})
        unknown = [s for s in cfg.splits if s not in found]
        if unknown:
            raise PipelineError(f"augment.splits: {unknown[0]!r} is not among the input's splits {found}")
        self.written_splits = [s for s in found if s in cfg.splits or cfg.copy_other_splits]
        self.samples = [s for s in samples if s.split in self.written_splits]
        self.frames = [f for f in _input_shards(inp, "frames") if f.split in self.written_splits]
        style = read_table(self.samples[0].path, columns=["prompt_style"]).column("prompt_style")
        self.prompt_cfg = resolve_prompt_config(cfg, corpus, str(style[0]) if len(style) else None)
        need = frames_schema(sorted(self.prompt_cfg.resolutions()))
        for f in self.frames:
            validate_schema(open_shard(f.path).schema_arrow, need, f.path)
        derived = cfg.noise_copies > 0 or cfg.paraphrase.enabled
        if cfg.write_prompt and derived and not any(f.split in cfg.splits for f in self.frames):
            raise PipelineError(
                f"{inp}/frames: augment.input: no frames shards for {cfg.splits}; new rows' prompts are "
                "rendered from frames (or set augment.write_prompt = false)"
            )
        self.pcfg = cfg.paraphrase.resolved() if cfg.paraphrase.enabled else cfg.paraphrase
        stored = {**to_dict(cfg), "paraphrase": self.pcfg.public(), "prompt": to_dict(self.prompt_cfg)}
        identity = {**stored, "paraphrase": self.pcfg.identity()}
        shards = [*self.samples, *self.frames]
        # the input's manifest too: its spec and prompt config decide the rows written
        read = [s.path for s in shards] + [p for p in [inp / MANIFEST] if p.is_file()]
        prints = fingerprints(read)
        roots = {"input": Path(cfg.input)}
        self.input_entries = [
            {
                "path": portable_name(s.path, out, roots),
                "kind": s.kind,
                "bytes": s.path.stat().st_size,
                "sha256": prints[str(s.path.absolute())],
            }
            for s in shards
        ]
        self.chash = identity_hash({k: v for k, v in identity.items() if k != "verify_prompts"})
        # Completion records bind to the config; the out dir's claim binds it to the input shards' content.
        super().__init__(out, stored, self.chash, digest_of(prints), prints, roots)
        self.state = out / STATE_DIR / "paraphrase.json"
        self.paraphrase_summary: dict[str, Any] = {}

    def plan(self) -> list[InputShard]:
        return self.samples + self.frames

    def up_to_date(self, plan: Sequence[InputShard]) -> dict[str, Any] | None:
        manifest = self.finished_manifest()
        if manifest is None:
            return None
        summary = augment_summary(self.out, manifest, 0, len(plan), "up to date")
        # this run asked nothing; the manifest keeps the counts of the run that wrote the output
        summary["paraphrase"] = {**summary["paraphrase"], "calls": 0, "cache_hits": 0, "errors": {}}
        return summary

    def tasks(self, todo: Sequence[InputShard]) -> list[ShardTask | CopyTask]:
        """Paraphrase the augmented splits' instructions once (cached), then one task per shard."""
        cfg, pcfg = self.cfg, self.pcfg
        pending = [s for s in todo if s.kind == "samples"]
        outcome = ParaphraseOutcome()
        if pcfg.enabled and any(s.split in cfg.splits for s in pending):
            cache = Path(pcfg.cache) if pcfg.cache else _default_cache()
            augmented = [s for s in self.samples if s.split in cfg.splits]
            outcome = paraphrase_instructions(_instructions(augmented), pcfg, cache, progress=self.progress)
            write_json_atomic(self.state, outcome.summary())
        self.paraphrase_summary = (
            outcome.summary() if outcome.instructions or not self.state.is_file() else _load(self.state)
        )
        source = pcfg.model if pcfg.enabled else ORIGINAL
        frame_files = tuple(f.path for f in self.frames)
        tasks: list[ShardTask | CopyTask] = []
        for s in todo:
            if s.kind == "frames":
                tasks.append(CopyTask(s, self.out, self.job_hash))
                continue
            augment = s.split in cfg.splits
            texts = {t for t, _ in _instructions([s])} if augment and pcfg.enabled else set()
            variants = {t: v for t, v in outcome.variants.items() if t in texts and v}
            job = (self.out, self.job_hash, cfg, self.prompt_cfg, self.corpus, frame_files)
            tasks.append(ShardTask(s, *job, variants, source, augment, bool(texts & outcome.failed)))
        return tasks

    def is_done(self, unit: InputShard) -> bool:
        """Done when its record validates and no paraphrase request of its instructions failed (an
        environment fault is retried by the next run, never cached as done)."""
        rec = load_valid_record(self.out, unit.unit_id, self.job_hash)
        return rec is not None and not rec.get("paraphrase_incomplete")

    def finish(
        self, plan: Sequence[InputShard], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        cfg, pcfg = self.cfg, self.pcfg
        units = list(self.samples) + list(self.frames)
        records = unit_records(self.out, [s.shard_id for s in units], self.job_hash, STAGE)
        manifest = manifest_core(self, records, output_spec(self.corpus, cfg, self.prompt_cfg))
        manifest.update(manifest_rows(cfg, units, records, self.corpus.manifest))
        manifest["paraphrase"] = {
            "backend": pcfg.backend,
            "model": pcfg.model if pcfg.enabled else "",
            "variants": pcfg.variants if pcfg.enabled else 0,
            **self.paraphrase_summary,
        }
        frame_splits = sorted({f.split for f in self.frames})
        card = partial(
            augment_card, out=self.out, sample_splits=self.written_splits, frame_splits=frame_splits
        )
        manifest = publish(
            self.out, public(manifest, self.out, self.roots), partial(card, corpus=self.corpus)
        )
        status = "augmented" if not reused else f"resumed ({reused} shards reused)"
        return augment_summary(self.out, manifest, written, reused, status)


def run(
    cfg: AugmentConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Augment (or finish augmenting) ``cfg.input`` into ``cfg.out``; returns a JSON-able summary."""
    return AugmentStage(cfg).run(progress=progress, executor=executor, jobs=jobs, address=address, wait=wait)


def output_spec(corpus: Corpus, cfg: AugmentConfig, prompt_cfg: PromptConfig) -> ObservationSpec | None:
    """The input's observation spec with the prompt config new rows were rendered with and the noise
    this run applied (None when the input records no spec: another tool's corpus)."""
    if corpus.spec is None:
        return None
    noise = cfg.noise if cfg.noise_copies and cfg.noise.active else None
    return corpus.spec.with_changes(prompt=prompt_cfg, noise=noise)


def _load(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
