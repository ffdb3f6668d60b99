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
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from solnav.pipeline.config import from_dict
from solnav.pipeline.errors import PipelineError, naming
from solnav.pipeline.jsonio import loads
from solnav.pipeline.obs.actions import CHUNK_SIZE, NUM_ACTIONS
from solnav.pipeline.obs.grids import Frame, Grid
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
    frames_schema,
    load_manifest_json,
    num_rows,
    open_shard,
    read_table,
    shard_files,
    validate_schema,
)
from solnav.pipeline.spec import ObservationSpec, spec_of_manifest

NO_NOISE = "{}"
SHARD_NAME = re.compile(r"^(?P<split>.+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.parquet$")


def shard_split(path: Path) -> str:
    """The split a shard file belongs to, from its HF-style name."""
    m = SHARD_NAME.match(Path(path).name)
    if m is None:
        raise PipelineError(f"{path}: shard name must be '{{split}}-NNNNN-of-NNNNN.parquet'")
    return m["split"]


def frame_resolutions(schema: pa.Schema) -> list[int]:
    """The grid resolutions a frames shard holds (its ``depth_{n}`` columns)."""
    return sorted(int(c.split("_")[1]) for c in schema.names if re.fullmatch(r"depth_\d+", c))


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


@dataclass
class _Shard:
    """One decoded frames shard: row index by (frames_key, step), grids as arrays, labels as codes."""

    index: dict[tuple[str, int], int]
    depth: dict[int, np.ndarray]
    codes: dict[tuple[str, int], np.ndarray]
    action: np.ndarray


class FrameStore:
    """Frames by ``(frames_key, step)`` over some frames shards, decoded a shard at a time.

    An index ``frames_key -> shard`` (one column per shard) is read up front, so samples whose trajectories
    live in another tool's differently cut frames shards are still found. Decoded shards keep labels as
    integer codes into one vocabulary; ``max_shards`` bounds how many stay decoded (0: all, what training
    wants; augment keeps two)."""

    def __init__(self, files: Sequence[Path], resolutions: Sequence[int], max_shards: int = 0) -> None:
        self.files = list(files)
        self.resolutions = sorted(set(resolutions))
        self.max_shards = max_shards
        self.key_file: dict[str, int] = {}
        for i, f in enumerate(self.files):
            pf = open_shard(f)
            have = frame_resolutions(pf.schema_arrow)
            missing = [n for n in self.resolutions if n not in have]
            if missing:
                n = missing[0]
                raise PipelineError(
                    f"{f}: the requested prompt needs {n}x{n} grids (columns depth_{n}, semantic_{n}, "
                    f"color_{n}); these frames have resolutions {have}"
                )
            validate_schema(pf.schema_arrow, frames_schema(self.resolutions), f)
            keys = read_table(f, columns=["frames_key"]).column("frames_key").unique().to_pylist()
            for k in keys:
                self.key_file.setdefault(k, i)
        self._lookup: dict[str, int] = {}
        self._vocab = np.asarray([], dtype=object)
        self._shards: OrderedDict[int, _Shard] = OrderedDict()

    def _shard(self, key: str) -> tuple[_Shard, int]:
        i = self.key_file.get(key)
        if i is None:
            raise PipelineError(f"frames: frames_key {key!r} is in no frames shard")
        if i not in self._shards:
            self._shards[i] = self._decode(self.files[i])
            while self.max_shards and len(self._shards) > self.max_shards:
                self._shards.popitem(last=False)
        self._shards.move_to_end(i)
        return self._shards[i], i

    def _decode(self, path: Path) -> _Shard:
        cols = ["frames_key", "step", "action"] + [
            f"{k}_{n}" for n in self.resolutions for k in ("depth", "semantic", "color")
        ]
        pf = open_shard(path)
        index: dict[tuple[str, int], int] = {}
        depth: dict[int, list[np.ndarray]] = {n: [] for n in self.resolutions}
        codes: dict[tuple[str, int], list[np.ndarray]] = {}
        taken: list[np.ndarray] = []
        rows = 0
        # Row group by row group: pyarrow cannot read a whole multi-group file whose grids are stored as
        # list<dictionary<string>> (another writer's choice) into one table.
        for g in range(pf.metadata.num_row_groups):
            with naming(path, "read"):
                table = pf.read_row_group(g, columns=cols)
            for r, (k, s) in enumerate(
                zip(table.column("frames_key").to_pylist(), table.column("step").to_pylist(), strict=True)
            ):
                index[(k, int(s))] = rows + r
            taken.append(table.column("action").to_numpy(zero_copy_only=False).astype(np.int64))
            for n in self.resolutions:
                depth[n].append(self._depth(table, n, path))
                for kind in ("semantic", "color"):
                    codes.setdefault((kind, n), []).append(self._codes(table, kind, n, path))
            rows += table.num_rows
        return _Shard(
            index,
            {n: np.concatenate(v) if v else np.zeros((0, n, n), np.float32) for n, v in depth.items()},
            {k: np.concatenate(v) for k, v in codes.items()},
            np.concatenate(taken) if taken else np.zeros(0, np.int64),
        )

    @staticmethod
    def _depth(table: pa.Table, n: int, path: Path) -> np.ndarray:
        d = pc.list_flatten(table.column(f"depth_{n}")).to_numpy(zero_copy_only=False)
        if d.size != table.num_rows * n * n:
            raise PipelineError(f"{path}: column 'depth_{n}': expected {n * n} values per frame")
        return d.astype(np.float32).reshape(-1, n, n)

    def _codes(self, table: pa.Table, kind: str, n: int, path: Path) -> np.ndarray:
        flat = pc.list_flatten(table.column(f"{kind}_{n}")).combine_chunks()
        if pa.types.is_dictionary(flat.type):
            flat = flat.cast(pa.string())
        if flat.null_count:
            raise PipelineError(f"{path}: column '{kind}_{n}': null label")
        enc = pc.dictionary_encode(flat)
        local = [self._code(v) for v in enc.dictionary.to_pylist()]
        idx = np.asarray(local, dtype=np.int32)[enc.indices.to_numpy(zero_copy_only=False)]
        if idx.size != table.num_rows * n * n:
            raise PipelineError(f"{path}: column '{kind}_{n}': expected {n * n} values per frame")
        return idx.reshape(-1, n, n)

    def _code(self, label: str) -> int:
        code = self._lookup.get(label)
        if code is None:
            code = self._lookup[label] = len(self._lookup)
            self._vocab = np.asarray(list(self._lookup), dtype=object)
        return code

    def _row(self, key: str, step: int) -> tuple[_Shard, int]:
        shard, i = self._shard(key)
        try:
            return shard, shard.index[(key, int(step))]
        except KeyError:
            raise PipelineError(f"{self.files[i]}: no frame for frames_key {key!r} step {step}") from None

    def frame(self, key: str, step: int) -> Frame:
        """The grids of one frame, as the prompt renderer takes them."""
        shard, row = self._row(key, step)
        return {
            n: Grid(
                shard.depth[n][row],
                self._vocab[shard.codes[("semantic", n)][row]],
                self._vocab[shard.codes[("color", n)][row]],
            )
            for n in self.resolutions
        }

    def actions(self, key: str, steps: Sequence[int]) -> list[int]:
        """The SOL-Nav actions taken at ``steps`` of trajectory ``key``."""
        out = []
        for s in steps:
            shard, row = self._row(key, s)
            out.append(int(shard.action[row]))
        return out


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
        manifest = load_manifest_json(root) if (root / "manifest.json").is_file() else None
        return cls(root, manifest, spec_of_manifest(manifest, str(root / "manifest.json")))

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
            return prompt_config_from_dict(doc, f"{self.root / 'manifest.json'}: config.prompt")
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


def _split_of(row: dict[str, Any]) -> str:
    split = row.get("split")
    if split:
        return str(split)
    return str(row["frames_key"]).split("/", 1)[0]
