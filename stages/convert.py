"""``pipeline run convert``: replay VLN-CE trajectories in a simulator and write the SOL-Nav corpus.

Plan (in this process): read every split's episodes + gt, group the episodes that share a path (R2R:
up to three instructions per ``trajectory_id``) into one trajectory when their start pose and actions
agree, sort trajectories by (scene, key) and cut each split into ``shards`` contiguous pieces. The plan
depends only on the inputs and the config, so shard names never change on resume.

Work (one task per shard, any executor): open each scene once, replay each trajectory once (gt actions,
or actions re-derived with the simulator's greedy follower), extract every frame's grids once, write
``frames/`` rows, then the ``samples/`` rows of every instruction on that trajectory with prompts rendered
from the stored grids. Shards are published atomically and followed by a completion record; a rerun
reuses every shard whose record validates. ``manifest.json`` accounts for every input episode.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import (
    FRAMES,
    SAMPLES,
    CorpusShard,
    CorpusStage,
    CorpusWriter,
    manifest_core,
    publish,
    unit_records,
)
from solnav.pipeline.episodes import Episode, Skipped
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import digest_of, fingerprints
from solnav.pipeline.obs.prompt import (
    PromptConfig,
)
from solnav.pipeline.portable import portable_name, public
from solnav.pipeline.recorded import LeRobotConfig
from solnav.pipeline.report import console
from solnav.pipeline.shards import (
    SCHEMA_VERSION,
    WriterOptions,
    frames_schema,
    shard_name,
)
from solnav.pipeline.sim.base import ActionSpaceConfig, SimConfig, resolve_sim
from solnav.pipeline.spec import ObservationSpec
from solnav.pipeline.stage import identity_hash
from solnav.stages.convert_manifest import convert_summary, corpus_card, manifest_accounting, skip_entry
from solnav.stages.convert_plan import group_trajectories, natural_key, plan_shards
from solnav.stages.convert_rows import drift, frames_table, samples_schema, samples_table
from solnav.stages.sources import Trajectory, TrajectoryProblem, get_source

STAGE = "convert"
PRELOAD = (
    "solnav.stages.convert",
    "solnav.stages.sources.vlnce",
    "solnav.pipeline.sim.mesh",
    "solnav.pipeline.obs.grids",
    "solnav.pipeline.obs.prompt",
    "solnav.pipeline.recorded",
)
"""Modules the local pool's fork server imports once for all workers."""


@dataclass
class ConvertConfig:
    """The ``[convert]`` table of a job manifest (see docs/convert.md for every key)."""

    episodes: Path
    """Dataset dir holding ``{split}/{split}.json.gz`` (R2R) or ``{split}/{split}_{role}.json.gz`` (RxR);
    ``lerobot``: the LeRobot dataset root(s) of each split under ``{split}/`` (or this dir, one split)."""
    out: Path
    scenes: Path | None = None
    """Scene root that episode ``scene_id`` paths are relative to (``data/scene_datasets``); not used by
    ``lerobot``, whose frames are recorded."""
    dataset: str = "r2r"
    """The input format: a registered source (:mod:`solnav.stages.sources`): ``r2r``, ``rxr``, ``lerobot``."""
    splits: list[str] = field(default_factory=lambda: ["train"])
    roles: list[str] = field(default_factory=lambda: ["guide"])
    """RxR only: which role files to read."""
    languages: list[str] = field(default_factory=list)
    """RxR: keep only these languages (empty: all)."""
    shards: int = 1
    """Shards per split (fewer if a split has fewer trajectories)."""
    actions: Literal["gt", "rederive"] = "gt"
    replay: Literal["pose", "simulate"] = "pose"
    """``actions = "gt"``: ``pose`` renders every step where the gt ``locations`` say habitat's agent was
    (``pipeline.sim.replay``; a trajectory without usable locations is simulated); ``simulate`` steps
    the gt actions in this backend's navigation, which can drift. Drift is reported either way."""
    write_prompt: bool = True
    resolutions: list[int] = field(default_factory=lambda: [6, 4, 2])
    share_paths: bool = True
    """Render a path shared by several instructions once (when their start pose and actions agree)."""
    limit: int = 0
    """Convert only the first N episodes of each split (0: all); the rest are recorded as skipped."""
    max_steps: int = 500
    follower_radius: float = 0.0
    """Re-derivation: waypoint radius of the greedy follower in metres (0: half a forward step)."""
    color_table: Path | None = None
    """A colour table TOML (docs/observation.md); default: the built-in table."""
    hash_scenes: bool = True
    """Identify scene files by content (sha256, cached by path / size / mtime); false: by size and mtime
    only, for scene sets too large to read even once. Either way a changed scene file is never "up to
    date"."""
    rederive_actions: ActionSpaceConfig = field(default_factory=ActionSpaceConfig)
    """``actions = "rederive"``: the action space to re-derive for (SOL-Nav: 0.25 m / 15 deg); it replaces
    the preset's (RxR-CE gt was recorded with 30 deg turns)."""
    sim: SimConfig = field(default_factory=SimConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    parquet: WriterOptions = field(default_factory=WriterOptions)
    lerobot: LeRobotConfig | None = None
    """``dataset = "lerobot"``: the ``[convert.lerobot]`` table (feature keys, actions, semantics)."""

    def __post_init__(self) -> None:
        get_source(self.dataset).check(self)
        if self.shards < 1:
            raise PipelineError(f"convert.shards: must be >= 1, got {self.shards}")
        if not self.splits:
            raise PipelineError("convert.splits: name at least one split")
        if len(set(self.splits)) != len(self.splits):
            raise PipelineError(f"convert.splits: duplicate split in {self.splits}")
        if self.max_steps < 1:
            raise PipelineError(f"convert.max_steps: must be >= 1, got {self.max_steps}")
        if self.limit < 0:
            raise PipelineError(f"convert.limit: must be >= 0, got {self.limit}")
        res = set(self.resolutions)
        if not res or len(res) != len(self.resolutions) or min(res) < 1:
            raise PipelineError(
                f"convert.resolutions: expected distinct positive integers, got {self.resolutions}"
            )
        missing = sorted(self.prompt.resolutions() - res)
        if self.write_prompt and missing:
            raise PipelineError(
                f"convert.resolutions: the prompt needs grid resolution(s) {missing}; "
                "add them or change convert.prompt"
            )
        # Resolve the camera preset here, so the config printed and stored is the one that runs.
        sim = resolve_sim(self.sim)
        if self.actions == "rederive":
            sim = replace(sim, actions=self.rederive_actions)
        self.sim = sim


# --- planning ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShardTask(CorpusShard):
    trajectories: tuple[Trajectory, ...]
    cfg: ConvertConfig
    config_hash: str

    @property
    def size(self) -> int:
        """Episodes in the shard (the progress bar counts them)."""
        return sum(len(t.episodes) for t in self.trajectories)


# --- the unit of work (runs in the workers) --------------------------------------------------------


def _color_table(cfg: ConvertConfig) -> Any:
    """The configured colour table (None: the default table of :mod:`pipeline.obs.colors`)."""
    if cfg.color_table is None:
        return None
    from solnav.pipeline.obs.colors import load_color_table

    return load_color_table(cfg.color_table)


def convert_shard(task: ShardTask, tick: Any) -> dict[str, Any]:
    """Replay one shard's trajectories and publish its frames + samples files, then its record."""
    cfg = task.cfg
    cpu0 = time.process_time()
    play = get_source(cfg.dataset).player(cfg, _color_table(cfg))
    name = shard_name(task.split, task.index, task.count)
    timing: Counter[str] = Counter()
    accounting: list[dict[str, Any]] = []
    frames = 0
    with CorpusWriter(task.out, task.shard_id, task.config_hash, cfg.parquet) as unit:
        fw = unit.open(task.path(FRAMES), frames_schema(cfg.resolutions))
        sw = unit.open(task.path(SAMPLES), samples_schema(cfg))
        for traj in task.trajectories:
            try:
                rep = play(traj)
            except TrajectoryProblem as exc:  # the trajectory's own fault only: anything else stops the job
                for ep in traj.episodes:
                    accounting.append(skip_entry(ep, exc.reason, f"trajectory {traj.frames_key}: {exc}"))
                tick(len(traj.episodes))
                continue
            timing.update(rep.timing)
            t0 = time.perf_counter()
            fw.write(frames_table(traj, rep, cfg, fw.schema))
            samples, prompt_s = samples_table(traj, rep, cfg)
            sw.write(samples)
            timing["prompt_s"] += prompt_s
            timing["write_s"] += time.perf_counter() - t0 - prompt_s
            frames += len(rep.frames)
            replayed = [p for p, _ in rep.poses] + [rep.final_position]
            for ep in traj.episodes:
                accounting.append(
                    {
                        "split": ep.split,
                        "episode_id": ep.episode_id,
                        "status": "converted",
                        "shard": name,
                        "frames_key": traj.frames_key,
                        "steps": len(rep.actions),
                        "replay": rep.mode,
                        **({} if rep.disagreements is None else {"step_disagreements": rep.disagreements}),
                        "drift": drift(replayed, ep.gt_locations),
                    }
                )
            tick(len(traj.episodes))
        t0 = time.perf_counter()
        infos = unit.close()
        timing["write_s"] += time.perf_counter() - t0
    unit.record({"frames": frames, "samples": infos[1].rows, "episodes": accounting})
    timing["cpu_s"] = time.process_time() - cpu0
    return {"shard": task.shard_id, "timing": dict(timing), "frames": frames, "samples": infos[1].rows}


# --- the stage ---------------------------------------------------------------------------------------


def input_files(cfg: ConvertConfig, files: Sequence[Path], episodes: Sequence[Episode]) -> dict[Path, str]:
    """Every file convert reads, with its kind: the source's (episodes, gt and scene files; recorded
    frames and a segmentation model) and the colour table."""
    kinds = get_source(cfg.dataset).input_files(cfg, files, episodes)
    if cfg.color_table is not None:
        kinds[Path(cfg.color_table)] = "color_table"
    return kinds


def _identity(cfg: ConvertConfig, kinds: dict[Path, str]) -> dict[str, str]:
    """``{path: sha256}`` of the inputs (with ``hash_scenes = false``, scene files by size and mtime)."""
    bulk = ("scene", "frames", "model")
    prints = fingerprints(p for p, k in kinds.items() if k not in bulk or cfg.hash_scenes)
    for p in kinds:
        if kinds[p] in bulk and not cfg.hash_scenes:
            st = p.stat()
            prints[str(p.absolute())] = f"stat:{st.st_size}:{st.st_mtime_ns}"
    return dict(sorted(prints.items()))


def input_roots(cfg: ConvertConfig) -> dict[str, Path]:
    """The roots published files name convert's inputs by (``episodes/...``, ``scenes/...``)."""
    roots = {"episodes": Path(cfg.episodes)}
    if cfg.scenes is not None:
        roots["scenes"] = Path(cfg.scenes)
    if cfg.color_table is not None:
        roots["color_table"] = Path(cfg.color_table).parent
    return {**roots, **get_source(cfg.dataset).roots(cfg)}


def _read_inputs(cfg: ConvertConfig) -> tuple[list[Episode], list[Skipped], dict[Path, str]]:
    """Every split's episodes (after ``limit``), the skipped ones with reasons, the files read (with
    their split)."""
    episodes: list[Episode] = []
    skipped: list[Skipped] = []
    files: dict[Path, str] = {}
    for split in cfg.splits:
        part = get_source(cfg.dataset).read_split(cfg, split)
        kept = sorted(part.episodes, key=lambda e: natural_key(e.episode_id))
        if cfg.limit:
            for ep in kept[cfg.limit :]:
                skipped.append(Skipped(split, ep.episode_id, "limit", f"beyond convert.limit={cfg.limit}"))
            kept = kept[: cfg.limit]
        episodes += kept
        skipped += part.skipped
        files.update({Path(f): split for f in part.files})
    return episodes, skipped, files


class ConvertStage(CorpusStage):
    """Units: the shards of every split (a fixed, sorted partition of the trajectories)."""

    name = STAGE
    unit_label = "episodes"
    unit_fn = convert_shard
    preload = PRELOAD

    def __init__(self, cfg: ConvertConfig) -> None:
        self.cfg = cfg
        stored = to_dict(cfg)
        # The output dir is not part of the job's identity; the shard schema version is.
        chash = identity_hash({**stored, "schema_version": SCHEMA_VERSION})
        self.episodes, self.skipped, files = _read_inputs(cfg)
        kinds = input_files(cfg, files, self.episodes)
        prints = _identity(cfg, kinds)
        roots = input_roots(cfg)
        self.input_entries = [
            {
                "path": portable_name(p, Path(cfg.out), roots),
                "kind": k,
                **({"dataset": cfg.dataset, "split": files[p]} if p in files else {}),
                "bytes": p.stat().st_size,
                "sha256": prints[str(p.absolute())],
            }
            for p, k in sorted(kinds.items())
        ]
        super().__init__(Path(cfg.out), stored, chash, digest_of(prints), prints, roots)

    def validate(self) -> None:
        """What every shard loads, loaded once before the out dir is touched: the colour table, the
        simulator backend, and for recorded frames the segmentation model and the video decoder. A job
        with nothing to convert is refused here too, naming why every episode was skipped."""
        _color_table(self.cfg)
        get_source(self.cfg.dataset).validate(self.cfg, self.episodes)
        if not self.episodes:
            reasons = Counter(s.reason for s in self.skipped)
            why = ", ".join(f"{r} {n}" for r, n in sorted(reasons.items())) or "no episode read"
            raise PipelineError(
                f"convert: nothing to convert in {self.cfg.episodes}: every episode of splits "
                f"{self.cfg.splits} was skipped ({why}); nothing was written"
            )

    def plan(self) -> list[ShardTask]:
        self.trajs, self.notes = group_trajectories(self.episodes, self.cfg.actions, self.cfg.share_paths)
        plan: list[ShardTask] = []
        for split in self.cfg.splits:
            pieces = plan_shards(self.trajs, split, self.cfg.shards)
            for i, piece in enumerate(pieces):
                plan.append(ShardTask(self.out, split, i, len(pieces), tuple(piece), self.cfg, self.job_hash))
        return plan

    def nothing_made(self, plan: Sequence[ShardTask]) -> str | None:
        """Every trajectory of every shard skipped while replaying (``max_steps`` below every path, a
        navigation map the starts all miss): the job converted nothing, which is not a corpus."""
        replayed = self.skip_reasons_if_empty(plan)
        if replayed is None:
            return None
        skips = [s.reason for s in self.skipped] + replayed
        why = ", ".join(f"{k} {n}" for k, n in sorted(Counter(skips).items()))
        return (
            f"convert: no episode of {self.cfg.episodes} was converted: all {len(skips)} were skipped "
            f"({why}); nothing was recorded as done"
        )

    def up_to_date(self, plan: Sequence[ShardTask]) -> dict[str, Any] | None:
        manifest = self.finished_manifest()
        if manifest is None:
            return None
        return convert_summary(
            self.out, manifest, written=0, reused=len(plan), status="up to date: nothing to do", timing={}
        )

    def finish(
        self, plan: Sequence[ShardTask], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        cfg = self.cfg
        timing: Counter[str] = Counter()
        for r in results:
            timing.update(r["timing"])
        records = unit_records(self.out, [t.shard_id for t in plan], self.job_hash, STAGE)
        manifest = manifest_core(self, records, observation_spec(cfg))
        manifest.update(manifest_accounting(cfg, records, self.skipped, self.notes))
        manifest = public(manifest, self.out, self.roots)  # publish adds the schema version
        splits = sorted({t.split for t in plan}, key=cfg.splits.index)
        manifest = publish(self.out, manifest, lambda m: corpus_card(cfg, self.out, splits, m))
        new_frames = sum(r["frames"] for r in results)
        timing_out = {k: round(v, 3) for k, v in sorted(timing.items())}
        timing_out["work_s"] = round(work_s, 3)
        timing_out["frames_per_s"] = round(new_frames / work_s, 1) if work_s > 0 and new_frames else 0.0
        status = "converted" if not reused else f"resumed ({reused} shards reused)"
        for split in manifest["empty_splits"] if self.progress else []:
            n = manifest["counts"]["splits"][split]["episodes"]
            console.print(
                f"[yellow]convert: split {split!r} has no converted episode[/] ({n} read, all skipped: "
                "reasons in manifest.json); it has no shards"
            )
        return convert_summary(
            self.out, manifest, written=written, reused=reused, status=status, timing=timing_out
        )


def run(
    cfg: ConvertConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Convert (or finish converting) a job; returns a JSON-able summary."""
    return ConvertStage(cfg).run(progress=progress, executor=executor, jobs=jobs, address=address, wait=wait)


def observation_spec(cfg: ConvertConfig) -> ObservationSpec:
    """The corpus's spec; recorded frames say so (render ``source``) and where depth and semantics
    came from."""
    spec = ObservationSpec.from_settings(cfg.sim, cfg.resolutions, _color_table(cfg), cfg.prompt)
    return get_source(cfg.dataset).spec(cfg, spec)
