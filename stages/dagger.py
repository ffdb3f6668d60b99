"""``pipeline run dagger``: roll a checkpoint out in the simulator on a corpus's episodes, mixed with the
expert, and write every visited state with the expert's chunk: the corpus the next round trains on.

The policy is trained only on the expert's states and has never seen its own mistakes; DAgger (Ross et
al., 2011) collects the states the policy itself reaches and labels them with what the expert would do
there. This stage follows StreamVLN's collector (``streamvln/streamvln_dagger.py``): beta = p^round mixing,
the follower aimed at the reference path's next waypoint as the expert, its takeover rule and its
keep-filter, every one a setting with the anchor's default (docs/train.md "DAgger rounds").

The output is a corpus of the source's schema, spec and card (readable by ``Corpus``, train,
``datasets``, DuckDB and polars), one trajectory per episode, plus per-row provenance columns (round,
beta, actor, the waypoint the expert aimed at, the checkpoint's hash). It is an ordinary batch stage:
validation before the claim, the lock, completion records per shard, resume after a kill with identical
output (the mixing draws are seeded per episode), ``-j`` and Ray.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from solnav.pipeline.config import from_dict, to_dict
from solnav.pipeline.corpus import (
    Corpus,
    CorpusStage,
    manifest_core,
    publish,
    unit_records,
)
from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.executors import worker_threads
from solnav.pipeline.hashing import digest_of, fingerprints, local_files
from solnav.pipeline.policy.checkpoint import checkpoint_files
from solnav.pipeline.policy.strategy import STRATEGIES
from solnav.pipeline.portable import portable_name, public
from solnav.pipeline.shards import SCHEMA_VERSION, WriterOptions
from solnav.pipeline.sim import check_backend
from solnav.pipeline.sim.follow import GOAL_RADIUS, MID_GOAL_RADIUS
from solnav.pipeline.stage import identity_hash
from solnav.stages.convert import ConvertConfig
from solnav.stages.convert_plan import natural_key, plan_shards
from solnav.stages.dagger_manifest import dagger_accounting, dagger_card, dagger_summary
from solnav.stages.dagger_rollout import STAGE, ShardTask, cached_policy, collect_shard
from solnav.stages.sources import Trajectory, get_source

PRELOAD = (
    "solnav.stages.dagger_rollout",
    "solnav.pipeline.sim.mesh",
    "solnav.pipeline.obs.grids",
    "solnav.pipeline.obs.prompt",
    "solnav.pipeline.policy.checkpoint",
)

ROUNDS_KEYS = ("out", "rounds", "rounds_out")
"""Keys that only say where outputs go or how many rounds ``pipeline rounds`` runs: not part of what a
collection is."""


@dataclass
class DaggerConfig:
    """The ``[dagger]`` table (docs/train.md "DAgger rounds" lists every key with its anchor)."""

    corpus: Path
    """A convert output: the spec, simulator, grids and stored prompt layout the collected corpus gets."""
    checkpoint: Path
    """The policy that acts (a train output dir; round k rolls out round k-1's checkpoint)."""
    out: Path
    episodes: Path | None = None
    """The episode files' dir; None: the source corpus's ``convert.episodes`` where that path exists."""
    scenes: Path | None = None
    """The scene root; None: the source corpus's ``convert.scenes`` where that path exists."""
    splits: list[str] = field(default_factory=lambda: ["train"])
    round: int = 1
    """The DAgger iteration this collection is (1, 2, ...): beta = p ** round."""
    p: float = 0.9
    """StreamVLN's ``dagger_p``: the expert acts a turn with probability beta = p ** round."""
    beta: float | None = None
    """A fixed beta instead of p ** round (0: the policy acts every turn it is not overruled)."""
    seed: int = 0
    """The mixing draws derive from it, the round and each episode id."""
    strategy: Literal["first", "chunk", "chain"] = "first"
    """How the policy's chunks are executed when it acts: use the strategy you evaluate with."""
    max_steps: int = 500
    turn_steps: int = 4
    """Actions a turn lasts, the expert's or the policy's (StreamVLN: ``num_future_steps``)."""
    mid_goal_radius: float = MID_GOAL_RADIUS
    goal_radius: float = GOAL_RADIUS
    takeover_stop_distance: float = 3.0
    """The expert takes over when the policy stops this far (geodesic m) or more from the goal ..."""
    takeover_error_ratio: float = 0.8
    """... or its actions differed from the expert's on more than this share of a leg's expected length
    (the gt length / the reference path's legs) ..."""
    takeover_max_errors: int = 12
    """... or on more than this many steps; it keeps control until the next waypoint is passed."""
    keep_goal_radius: float = 0.5
    """Keep-filter: the episode must end within this distance of the goal ..."""
    keep_ratio: float = 0.85
    """... with a relative path length (reference / walked) below this, or below ``keep_ratio_takeover``
    when the expert took over."""
    keep_ratio_takeover: float = 0.93
    limit: int = 0
    """Roll out only the first N episodes of each split (0: all)."""
    shards: int = 2
    parquet: WriterOptions = field(default_factory=WriterOptions)
    rounds: int = 2
    """``pipeline rounds``: how many rounds of collect, train on the union, evaluate."""
    rounds_out: Path = Path("out/dagger")
    """``pipeline rounds``: where each round's outputs go (``round-{k}/collect|train|eval``)."""

    def __post_init__(self) -> None:
        checks = [
            (self.round >= 1, "round", "must be >= 1"),
            (0.0 <= self.p <= 1.0, "p", "must be in [0, 1]"),
            (self.beta is None or 0.0 <= self.beta <= 1.0, "beta", "must be in [0, 1]"),
            (self.strategy in STRATEGIES, "strategy", f"expected one of {', '.join(STRATEGIES)}"),
            (self.max_steps >= 1, "max_steps", "must be >= 1"),
            (self.turn_steps >= 1, "turn_steps", "must be >= 1"),
            (self.mid_goal_radius > 0 and self.goal_radius > 0, "goal_radius", "radii must be > 0"),
            (self.takeover_max_errors >= 0, "takeover_max_errors", "must be >= 0"),
            (self.keep_goal_radius > 0, "keep_goal_radius", "must be > 0"),
            (self.limit >= 0, "limit", "must be >= 0"),
            (self.shards >= 1, "shards", "must be >= 1"),
            (self.rounds >= 1, "rounds", "must be >= 1"),
            (
                bool(self.splits) and len(set(self.splits)) == len(self.splits),
                "splits",
                "name distinct splits",
            ),
        ]
        for ok, key, why in checks:
            if not ok:
                raise PipelineError(f"dagger.{key}: {why}, got {getattr(self, key, None)!r}")

    @property
    def beta_value(self) -> float:
        """The expert's share of turns: ``beta``, else p ** round (StreamVLN: 0 when p is 0)."""
        if self.beta is not None:
            return float(self.beta)
        return 0.0 if self.p == 0 else float(self.p**self.round)


def _local(cfg_value: Path | None, recorded: Any, key: str) -> Path:
    """A path setting, or the source corpus's recorded one when it exists here."""
    if cfg_value is not None:
        return Path(cfg_value)
    if isinstance(recorded, str) and Path(recorded).exists():
        return Path(recorded)
    raise PipelineError(
        f"dagger.{key}: not set, and the source corpus's convert.{key} ({recorded!r}) is not found here"
    )


def source_config(cfg: DaggerConfig, corpus: Corpus) -> ConvertConfig:
    """The convert config the source corpus was made with, pointed at this machine's episodes and
    scenes: its dataset, simulator, grids and prompt layout are the collected corpus's."""
    where = f"{corpus.root}/manifest.json"
    if corpus.stage != "convert" or corpus.spec is None or corpus.manifest is None:
        raise PipelineError(
            f"dagger.corpus: {corpus.root}: expected a convert output (stage convert, with a spec)"
        )
    doc = dict(corpus.manifest.get("config") or {})
    episodes = _local(cfg.episodes, doc.get("episodes"), "episodes")
    scenes = _local(cfg.scenes, doc.get("scenes"), "scenes")
    doc.update(episodes=str(episodes), scenes=str(scenes), out=str(cfg.out), color_table=None, limit=0)
    ccfg = from_dict(ConvertConfig, doc, f"{where}: config")
    if get_source(ccfg.dataset).recorded:
        raise PipelineError(
            f"dagger.corpus: {corpus.root} holds recorded frames ({ccfg.dataset}); DAgger needs a simulator"
        )
    return replace(ccfg, splits=list(cfg.splits), actions="gt")


def _trajectory(ep: Episode, round_: int) -> Trajectory:
    """A rollout is its own trajectory (rollouts differ per instruction); its key names the round."""
    return Trajectory(
        ep.split, f"r{round_}/{ep.episode_id}", ep.scene, ep.scene_path, ep.start_position, ep.start_yaw,
        None, tuple(ep.reference_path), (ep,),
    )  # fmt: skip


class DaggerStage(CorpusStage):
    """Units: the shards of every split (a fixed, sorted partition of the episodes)."""

    name = STAGE
    unit_label = "episodes"
    unit_fn = collect_shard
    preload = PRELOAD

    def __init__(self, cfg: DaggerConfig, threads: int = 0) -> None:
        if not Path(cfg.checkpoint).is_dir():
            raise PipelineError(f"dagger.checkpoint: {cfg.checkpoint}: not found (a train output dir)")
        self.cfg = cfg
        try:
            self.source = Corpus.open(cfg.corpus)
        except PipelineError as exc:
            raise PipelineError(f"dagger.corpus: {exc}") from None
        self.ccfg = source_config(cfg, self.source)
        self.episodes = self._read_episodes()
        self.policy = cached_policy(cfg.checkpoint)
        self.threads = threads
        stored = to_dict(cfg)
        identity = {k: v for k, v in stored.items() if k not in ROUNDS_KEYS}
        job_hash = identity_hash({**identity, "schema_version": SCHEMA_VERSION})
        kinds = self._input_kinds()
        prints = dict(sorted(fingerprints(kinds).items()))
        self.checkpoint_sha256 = digest_of(fingerprints(checkpoint_files(cfg.checkpoint)))
        roots = {
            "episodes": self.ccfg.episodes,
            "scenes": Path(self.ccfg.scenes or "."),
            "corpus": cfg.corpus,
            "checkpoint": cfg.checkpoint,
        }
        self.input_entries = [
            {"path": portable_name(p, Path(cfg.out), roots), "kind": k, "bytes": p.stat().st_size,
             "sha256": prints[str(p.absolute())]}
            for p, k in sorted(kinds.items())
        ]  # fmt: skip
        super().__init__(Path(cfg.out), stored, job_hash, digest_of(prints), prints, roots)

    def _read_episodes(self) -> list[Episode]:
        episodes: list[Episode] = []
        self.files: dict[Path, str] = {}
        for split in self.cfg.splits:
            part = get_source(self.ccfg.dataset).read_split(self.ccfg, split)
            kept = sorted(part.episodes, key=lambda e: natural_key(e.episode_id))
            episodes += kept[: self.cfg.limit] if self.cfg.limit else kept
            self.files.update({Path(f): split for f in part.files})
        return episodes

    def _input_kinds(self) -> dict[Path, str]:
        """Every file a collection reads: episodes, gt and scenes, the checkpoint, its base encoder
        (when a local dir) and the source corpus's manifest (its spec and settings)."""
        kinds = get_source(self.ccfg.dataset).input_files(self.ccfg, list(self.files), self.episodes)
        kinds.update({p: "checkpoint" for p in checkpoint_files(self.cfg.checkpoint)})
        kinds.update({p: "model" for p in local_files(self.policy.base_source)})
        kinds[Path(self.cfg.corpus) / "manifest.json"] = "corpus"
        return kinds

    def validate(self) -> None:
        """The backend, the checkpoint against the source corpus's spec, and something to roll out."""
        check_backend(self.ccfg.sim)
        self.policy.check_corpus(self.source)
        missing = sorted(self.policy.prompt_config.resolutions() - set(self.ccfg.resolutions))
        if missing:
            raise PipelineError(
                f"dagger.checkpoint: its prompt needs grid resolution(s) {missing}; the corpus has "
                f"{self.ccfg.resolutions}"
            )
        if not self.episodes:
            raise PipelineError(f"dagger: no episode in splits {self.cfg.splits} of {self.ccfg.episodes}")
        bare = [e.episode_id for e in self.episodes if not e.reference_path and not e.goals]
        if bare:
            raise PipelineError(f"dagger: episode {bare[0]} has no reference_path or goal for the expert")

    def plan(self) -> list[ShardTask]:
        trajs = [_trajectory(ep, self.cfg.round) for ep in self.episodes]
        rules = self.source.spec.color_table_object().to_dict() if self.source.spec is not None else None
        plan: list[ShardTask] = []
        for split in self.cfg.splits:
            pieces = plan_shards(trajs, split, self.cfg.shards)
            for i, piece in enumerate(pieces):
                plan.append(
                    ShardTask(self.out, split, i, len(pieces), tuple(piece), self.cfg, self.ccfg, rules,
                              self.job_hash, self.checkpoint_sha256, self.threads)
                )  # fmt: skip
        return plan

    def nothing_made(self, plan: Sequence[ShardTask]) -> str | None:
        """No episode kept: an empty corpus is never a result; the reasons are named."""
        skips = self.skip_reasons_if_empty(plan)
        if skips is None:
            return None
        reasons = Counter(skips)
        why = ", ".join(f"{k} {n}" for k, n in sorted(reasons.items()))
        return (
            f"dagger: no episode was kept ({why}); loosen dagger.keep_ratio / keep_ratio_takeover / "
            "keep_goal_radius or raise max_steps; nothing was recorded as done"
        )

    def up_to_date(self, plan: Sequence[ShardTask]) -> dict[str, Any] | None:
        manifest = self.finished_manifest()
        if manifest is None:
            return None
        return dagger_summary(
            self.out, manifest, written=0, reused=len(plan), status="up to date: nothing to do"
        )

    def finish(
        self, plan: Sequence[ShardTask], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        records = unit_records(self.out, [t.unit_id for t in plan], self.job_hash, STAGE)
        assert self.source.spec is not None
        manifest = manifest_core(self, records, self.source.spec)
        manifest.update(dagger_accounting(self.cfg, records, self.checkpoint_sha256))
        manifest = public(manifest, self.out, self.roots)
        # relative to the output, not by root name: a round's manifest names the round that acted
        manifest["dagger"]["checkpoint"] = portable_name(Path(self.cfg.checkpoint).absolute(), self.out)
        manifest = publish(self.out, manifest, lambda m: dagger_card(self.cfg, self.ccfg, self.out, m))
        rollout_s = sum(r["timing"].get("rollout_s", 0.0) for r in results)
        status = "collected" if not reused else f"resumed ({reused} shards reused)"
        summary = dagger_summary(self.out, manifest, written=written, reused=reused, status=status)
        return {**summary, "timing": {"work_s": round(work_s, 3), "rollout_s": round(rollout_s, 3)}}


def run(
    cfg: DaggerConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Collect (or finish collecting) one DAgger round; returns a JSON-able summary."""
    stage = DaggerStage(cfg, worker_threads(executor, jobs))
    return stage.run(progress=progress, executor=executor, jobs=jobs, address=address, wait=wait)
