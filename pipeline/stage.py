"""One skeleton for what every batch stage repeats (convert, augment, eval).

The executor owns resume by completion markers (the datatrove habit): a stage only says what its units
of work are, how one is done and what to write when all are done. :meth:`BatchStage.run` does the rest,
in this order, the same for every stage:

1. ``plan()``: the units (deterministic from inputs + config, so names never change on resume);
2. options checked (executor, jobs), then ``validate()``: everything the units will load (tables,
   models, backends, libraries) is loaded once here, so a fault of the environment or the configuration
   stops the job before anything is written instead of failing (or being skipped) unit by unit; then
   the out dir is checked to be this project's (:mod:`solnav.pipeline.outdir`), read only;
3. the out dir is locked for the run (:mod:`solnav.pipeline.lock`: a second run stops, or waits with
   ``--wait``), claimed for this config (``config.json``; another config is refused, unless the claim
   has no results yet: a run that stopped before its first unit) and temporaries a killed run left are
   removed, under the lock;
4. units whose completion record validates are skipped; with nothing left and a finished output, the
   stage reports "up to date";
5. ``tasks(todo)`` turns the pending units into picklable tasks (a stage may do shared work here once,
   e.g. augment's paraphrases), which ``run_tasks`` runs on the chosen executor with a progress bar;
6. ``finish(plan, results, written, reused, work_s)`` writes the manifest (with the package version)
   and returns the JSON-able summary; unless ``nothing_made(plan)`` says that the units made nothing at
   all: then their records are removed and the job stops (a run in which every unit failed never
   records completion).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from dataclasses import asdict
from importlib.metadata import PackageNotFoundError, version
from importlib.util import find_spec
from logging import Logger
from pathlib import Path
from typing import Any, ClassVar, Protocol

from solnav.pipeline.config import config_hash
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.executors import TaskFn, run_tasks
from solnav.pipeline.hashing import digest_of
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.lock import out_dir_lock
from solnav.pipeline.logs import stage_log
from solnav.pipeline.outdir import check_out_dir
from solnav.pipeline.report import RateProgress
from solnav.pipeline.shards import TMP_MARK, ShardInfo, sha256_file, write_json_atomic

EXECUTORS = ("local", "ray")
CLAIM = "config.json"
"""The claim: which stage, config and inputs an out dir is bound to (published)."""
STATE_DIR = "_state"
"""Completion records, one JSON per unit, and the local input map (never published)."""
INPUTS_FILE = "inputs.json"
"""Under ``_state/``: the local ``{absolute path: sha256}`` of the inputs (never published)."""


class Unit(Protocol):
    """A unit of work: its completion record is ``_state/{unit_id}.json``; ``size`` feeds the bar."""

    @property
    def unit_id(self) -> str: ...

    @property
    def size(self) -> int: ...


def package_version() -> str:
    """The installed solnav-pipeline version (recorded in every manifest)."""
    try:
        return version("solnav-pipeline")
    except PackageNotFoundError:
        return "unknown"


def identity_hash(identity: dict[str, Any]) -> str:
    """The hash that keys resumability: the config without its ``out`` dir (moving an output does not
    change what it is)."""
    return config_hash({k: v for k, v in identity.items() if k != "out"})


def check_options(executor: str, jobs: int) -> None:
    """Executor options, refused before any output exists."""
    if executor not in EXECUTORS:
        raise PipelineError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if jobs < 1:
        raise PipelineError(f"-j/--jobs: must be >= 1, got {jobs}")
    if executor == "ray" and find_spec("ray") is None:
        raise SetupError("--executor ray: ray is not installed (pip install 'solnav-pipeline[ray]')")


# --- the claim, completion records, temporaries ----------------------------------------------------


def record_path(out_dir: Path, shard_id: str) -> Path:
    return Path(out_dir) / STATE_DIR / f"{shard_id}.json"


def write_record(
    out_dir: Path, shard_id: str, config_hash: str, files: Sequence[ShardInfo], extra: dict
) -> None:
    """Mark a shard complete (after its files are in place)."""
    rec = {"shard": shard_id, "config_hash": config_hash, "files": [asdict(f) for f in files], **extra}
    write_json_atomic(record_path(out_dir, shard_id), rec)


def load_valid_record(
    out_dir: Path, shard_id: str, config_hash: str, *, verify_hash: bool = True
) -> dict | None:
    """The shard's completion record if it exists and its files match it (size, sha256), else None."""
    p = record_path(out_dir, shard_id)
    if not p.is_file():
        return None
    try:
        rec = read_json(p)
    except (OSError, PipelineError):  # a damaged record is no record: the shard is redone
        return None
    if not isinstance(rec, dict) or rec.get("config_hash") != config_hash:
        return None
    files = rec.get("files", [])
    if not isinstance(files, list) or not all(isinstance(f, dict) for f in files):
        return None
    for f in files:
        fp = Path(out_dir) / str(f.get("path"))
        if not fp.is_file() or fp.stat().st_size != f.get("bytes"):
            return None
        if verify_hash and sha256_file(fp) != f.get("sha256"):
            return None
    return rec


def remove_temporaries(out_dir: Path) -> int:
    """Delete temporary files a killed run left behind; returns how many."""
    n = 0
    for p in Path(out_dir).rglob(f".*{TMP_MARK}*"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    return n


def claim_out_dir(
    out_dir: Path,
    stage: str,
    config: dict[str, Any],
    config_hash: str,
    inputs_hash: str | None = None,
    inputs: dict[str, str] | None = None,
    roots: Mapping[str, Path] | None = None,
    *,
    results: bool = True,
) -> bool:
    """Bind ``out_dir`` to one config and the content of its input files: store them on first use,
    refuse others later (naming the first input file that changed, when ``inputs`` fingerprints are
    given). Returns True if the directory was already bound to this config and these inputs (a rerun).
    ``results``: whether the directory holds results of its claim (completion records, a manifest); a
    claim without any (a run that stopped before its first unit was done) is replaced, not refused, so a
    setting or an input file fixed after such a stop runs: nothing of the old claim can mix in.

    ``config.json`` is published, so its config and input names are portable (:mod:`solnav.pipeline.portable`,
    ``roots`` name the input roots); the ``{absolute path: sha256}`` map the refusal names a file from is
    kept in ``_state/inputs.json``."""
    from solnav.pipeline.portable import public

    out_dir = Path(out_dir)
    p = out_dir / CLAIM
    if check_claim(out_dir, stage, config_hash, inputs_hash, inputs, results=results):
        return True
    doc = {"stage": stage, "config_hash": config_hash, "inputs_sha256": inputs_hash}
    doc["config"] = public(config, out_dir, roots)
    if inputs is not None:
        write_json_atomic(out_dir / STATE_DIR / INPUTS_FILE, inputs)
        doc["inputs"] = public(inputs, out_dir, roots)
    write_json_atomic(p, doc)
    return False


def check_claim(
    out_dir: Path,
    stage: str,
    job_hash: str,
    inputs_hash: str | None,
    inputs: dict[str, str] | None,
    *,
    results: bool,
    claim: str = CLAIM,
) -> bool:
    """The one claim rule of every stage (train's claim file is ``train_config.json``): True when the
    out dir is bound to this job and these inputs (a rerun); False when it is free (no claim, or the
    claim of a run that stopped before any result, which the caller replaces); otherwise refused, naming
    the other config or the first input file that changed."""
    from solnav.pipeline.outdir import read_claim

    p = Path(out_dir) / claim
    if not p.is_file():
        return False
    problem = _claim_problem(Path(out_dir), read_claim(p), stage, job_hash, inputs_hash, inputs)
    if problem is None:
        return True
    if results:
        raise PipelineError(problem)
    return False


def _claim_problem(
    out_dir: Path,
    prev: dict[str, Any],
    stage: str,
    config_hash: str,
    inputs_hash: str | None,
    inputs: dict[str, str] | None,
) -> str | None:
    """Why the claim ``prev`` is not this run's (another stage or config, other input files), or None."""
    from solnav.pipeline.hashing import first_change

    if prev["config_hash"] != config_hash or prev["stage"] != stage:
        return (
            f"{out_dir}: holds a {prev['stage']} run with config hash {prev['config_hash']}, "
            f"this config hashes to {config_hash}; use another out dir or remove it (outputs never mix)"
        )
    before = _local_inputs(out_dir, prev)
    recorded = prev.get("inputs_sha256") or (digest_of(before) if before is not None else None)
    if recorded == inputs_hash:
        return None
    what = (
        first_change(before, inputs)
        if before is not None and inputs is not None
        else f"inputs sha256 {prev.get('inputs_sha256')}, now {inputs_hash}"
    )
    return (
        f"{out_dir}: was written from other input files ({what}); use another out dir or remove it "
        "(it is never reported up to date for changed inputs)"
    )


def has_records(out_dir: Path, finals: Sequence[str] = ()) -> bool:
    """Whether ``out_dir`` holds one of a stage's ``finals`` (a corpus's manifest) or any completion
    record, whatever config they were written for (an unreadable file under ``_state/`` counts: never
    assume it away)."""
    out_dir = Path(out_dir)
    if any((out_dir / name).is_file() for name in finals):
        return True
    for path in (out_dir / STATE_DIR).rglob("*.json"):
        if path == out_dir / STATE_DIR / INPUTS_FILE:
            continue
        try:
            doc = read_json(path)
        except (OSError, PipelineError):
            return True
        if isinstance(doc, dict) and "shard" in doc:
            return True
    return False


def _local_inputs(out_dir: Path, prev: dict[str, Any]) -> dict[str, str] | None:
    """The ``{absolute path: sha256}`` map an output was written from (``_state/inputs.json``; outputs
    written before it existed keep it in ``config.json``)."""
    local = out_dir / STATE_DIR / INPUTS_FILE
    published = prev.get("inputs")
    if published is None and isinstance(prev.get("data_sha256"), dict):  # train's claim before "inputs"
        published = {**prev["data_sha256"], **(prev.get("model_sha256") or {})}
    try:
        doc = read_json(local) if local.is_file() else published
    except (OSError, PipelineError):
        doc = published
    return doc if isinstance(doc, dict) else None


class BatchStage:
    """Subclass and supply :meth:`plan`, :attr:`unit_fn`, :meth:`finish` (and optionally
    :meth:`tasks`, :meth:`is_done`, :meth:`up_to_date`)."""

    name: ClassVar[str]
    unit_label: ClassVar[str] = "items"
    unit_fn: ClassVar[TaskFn]
    """Module-level function ``fn(task, tick) -> result`` the executor runs (it is pickled)."""
    preload: ClassVar[tuple[str, ...]] = ()
    locks_out: ClassVar[bool] = True
    """Whether :meth:`run` locks ``out`` (False where a caller already holds a lock above it)."""

    def __init__(
        self,
        out: Path,
        stored: dict[str, Any],
        job_hash: str,
        inputs_hash: str | None = None,
        inputs: dict[str, str] | None = None,
        roots: Mapping[str, Path] | None = None,
    ) -> None:
        self.out = Path(out)
        self.stored = stored
        """The resolved config, as stored with the output."""
        self.job_hash = job_hash
        """What completion records are bound to (config identity, and inputs where a stage says so)."""
        self.inputs_hash = inputs_hash
        self.inputs = inputs
        """``{path: sha256}`` of every file the stage reads (a changed one is named when refused)."""
        self.roots = dict(roots or {})
        """Named input roots: how published files name the inputs (:mod:`solnav.pipeline.portable`)."""
        self.progress = True
        """Whether this run shows progress (set by :meth:`run`; a stage's own shared work follows it)."""

    # --- what a stage supplies ---

    def plan(self) -> Sequence[Any]:
        raise NotImplementedError

    def tasks(self, todo: Sequence[Any]) -> list[Any]:
        """Pending units -> tasks for the executor (default: the units themselves)."""
        return list(todo)

    def validate(self) -> None:
        """Load and check what the units use (tables, models, backends); raise ``SetupError`` /
        ``PipelineError``. Runs before the out dir is touched."""

    def has_results(self) -> bool:
        """Whether the out dir holds results of its claim (a claim without any is replaced, not
        refused: see :func:`claim_out_dir`)."""
        return has_records(self.out)

    def is_done(self, unit: Any) -> bool:
        return load_valid_record(self.out, unit.unit_id, self.job_hash) is not None

    def up_to_date(self, plan: Sequence[Any]) -> dict[str, Any] | None:
        """The summary of a finished output when nothing is left to do, else None (work the rest)."""
        return None

    def finish(
        self, plan: Sequence[Any], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        raise NotImplementedError

    def nothing_made(self, plan: Sequence[Any]) -> str | None:
        """Why the finished units made nothing at all (every item of every unit skipped), else None.
        Such a run records no completion: its units' records are removed and the job stops, so a fixed
        setting or input reruns instead of meeting a finished empty output."""
        return None

    def close(self) -> None:
        """Release what the tasks held in this process (the inline executor runs them here)."""

    # --- the skeleton ---

    def run(
        self,
        *,
        progress: bool = True,
        executor: str = "local",
        jobs: int = 1,
        address: str | None = None,
        wait: bool = False,
    ) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.progress = progress
        check_options(executor, jobs)
        plan = list(self.plan())
        self.validate()
        check_out_dir(self.out, self.name)
        with out_dir_lock(self.out, wait=wait) if self.locks_out else nullcontext():
            summary = self._run_locked(plan, executor, jobs, address)
        return {**summary, "seconds": round(time.perf_counter() - t0, 3)}

    def _run_locked(self, plan: list[Any], executor: str, jobs: int, address: str | None) -> dict[str, Any]:
        self.out.mkdir(parents=True, exist_ok=True)
        rerun = claim_out_dir(
            self.out,
            self.name,
            self.stored,
            self.job_hash,
            self.inputs_hash,
            self.inputs,
            self.roots,
            results=self.has_results(),
        )
        with stage_log(self.out, self.name) as log:
            log.info("%s: %s, config hash %s, %d units", self.name, self.out, self.job_hash[:16], len(plan))
            summary = self._work(plan, rerun, executor, jobs, address, log)
            log.info("%s: %s", self.name, summary.get("status", "done"))
            return summary

    def _work(
        self, plan: list[Any], rerun: bool, executor: str, jobs: int, address: str | None, log: Logger
    ) -> dict[str, Any]:
        removed = remove_temporaries(self.out)
        todo = [u for u in plan if not self.is_done(u)]
        reused = len(plan) - len(todo)
        if not todo and rerun:
            summary = self.up_to_date(plan)
            if summary is not None:
                log.info(
                    "%s: %s is up to date (%d units complete); nothing to do", self.name, self.out, len(plan)
                )
                return summary
        if reused:
            log.info(
                "%s: resuming; %d of %d units already complete, %d temp files removed",
                self.name,
                reused,
                len(plan),
                removed,
            )
        tasks = self.tasks(todo)
        bar = RateProgress(self.name, self.unit_label, sum(u.size for u in todo), self.progress)
        t_work = time.perf_counter()
        try:
            results = run_tasks(
                type(self).unit_fn,
                tasks,
                executor=executor,  # type: ignore[arg-type]
                jobs=jobs,
                address=address,
                on_tick=bar.tick,
                preload=self.preload,
            )
        finally:
            bar.close()
            self.close()
        work_s = time.perf_counter() - t_work
        why = self.nothing_made(plan)
        if why is not None:
            for unit in plan:
                record_path(self.out, unit.unit_id).unlink(missing_ok=True)
            raise PipelineError(why)
        return self.finish(plan, results, written=len(todo), reused=reused, work_s=work_s)
