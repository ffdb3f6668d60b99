"""How eval observes: the simulator, grids, colour table and prompt every policy runs with, from the eval
config and the checkpoint's observation spec."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from solnav.eval.agents import CheckpointAgent
from solnav.eval.config import EvalConfig
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.obs.segment import model_source
from solnav.pipeline.sim.base import SimConfig, resolve_sim
from solnav.pipeline.spec import ObservationSpec, check_spec


@dataclass(frozen=True)
class Observing:
    """How eval observes: the simulator, grids and colour table every policy runs with, resolved from
    the eval config and the checkpoint's observation spec (:func:`resolve_observing`)."""

    sim: SimConfig
    resolutions: tuple[int, ...]
    color_rules: dict[str, Any] | None
    spec: ObservationSpec | None
    """The checkpoint's spec (None: no checkpoint, or one without a spec)."""
    mismatches: tuple[dict[str, Any], ...] = ()
    """Differences from the spec that ``eval.allow_spec_mismatch`` let through."""


_OVERRIDE_HINT = (
    "set eval.allow_spec_mismatch = ['{key}'] to evaluate with it anyway (recorded in the summary)"
)


def resolve_observing(cfg: EvalConfig, checkpoint: CheckpointAgent | None) -> tuple[Observing, PromptConfig]:
    """Simulator, grids, colour table and prompt for this eval: what the config names, else the
    checkpoint's observation spec; a named setting that differs from the spec is refused (exit 2, key and
    both values) unless ``eval.allow_spec_mismatch`` lists its key."""
    from solnav.pipeline.obs.colors import load_color_table

    spec = checkpoint.policy.spec if checkpoint is not None else None
    if cfg.sim is not None:
        sim = resolve_sim(cfg.sim)
    else:
        sim = spec.sim_config() if spec is not None else resolve_sim(SimConfig())
    default_res = spec.resolutions if spec is not None else (6, 4, 2)
    resolutions = tuple(cfg.resolutions) if cfg.resolutions else tuple(default_res)
    if cfg.color_table is not None:
        table = load_color_table(cfg.color_table)
    else:
        table = spec.color_table_object() if spec is not None else None
    prompt = cfg.prompt or (checkpoint.prompt_config if checkpoint is not None else PromptConfig())
    if cfg.segment is not None and sim.render != "full":
        raise PipelineError(f"eval.segment: the model needs full frames; eval.sim.render is {sim.render!r}")
    mismatches: list[dict[str, Any]] = []
    if spec is not None:
        mine = ObservationSpec.from_settings(sim, resolutions, table, prompt)
        if cfg.segment is not None:
            mine = mine.with_changes(semantic_source=model_source(cfg.segment.model))
        mismatches = check_spec(
            spec,
            mine,
            what="eval",
            reference=f"checkpoint {cfg.checkpoint}",
            key_prefix="eval.",
            allow=cfg.allow_spec_mismatch,
            hint=_OVERRIDE_HINT,
        )
    rules = table.to_dict() if table is not None else None
    return Observing(sim, resolutions, rules, spec, tuple(mismatches)), prompt
