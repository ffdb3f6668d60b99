"""The observation spec: everything that determines what a frame and a prompt look like, in one small
versioned record that travels with the data.

Convert writes it into ``manifest.json`` (key ``observation_spec``) and the dataset card; augment copies
it and records its noise; train stores it in the checkpoint (``observation_spec.json``); eval and predict
take their defaults from the checkpoint's spec and refuse a differing setting, naming the key and both
values, unless the key is listed in an explicit override (``allow_spec_mismatch``), which is recorded.

What is compared (:meth:`ObservationSpec.flat`): the sensor (resolution, HFOV, sensor height, depth
range), the action space, the action chunk size, the render mode, the grid resolutions, the colour table
(by digest; the table itself is embedded so a reader can rebuild it), the semantic label set and the
prompt config. What is recorded but not compared: the backend that rendered the frames (a mesh-converted
corpus evaluated in habitat is a legitimate conformance check) and the noise a corpus or a training run
applied (noise is a training augmentation, not an observation setting).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from solnav.pipeline.config import from_dict, to_dict
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import CHUNK_SIZE
from solnav.pipeline.obs.colors import (
    DEFAULT_COLOR_TABLE,
    ColorTable,
    color_table_from_dict,
    load_color_table,
)
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig, prompt_config_from_dict
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.sim.base import BACKENDS, ActionSpaceConfig, AgentConfig, CameraConfig, SimConfig

SPEC_VERSION = 2
READS_VERSIONS = (1, 2)
"""Version 2 added ``semantic_source`` and ``depth_source``; a version-1 spec reads with both
``simulator``."""
LEGACY_CHUNK_SIZE = 4
"""The chunk size of a spec without ``chunk_size`` (every corpus and checkpoint written before the spec
recorded it), so they still load and compare equal."""
SPEC_FILE = "observation_spec.json"
"""The spec's file name in a train output directory."""

SEMANTIC_LABEL_SET = "mpcat40"
_NOT_COMPARED = ("backend", "agent", "noise", "version", "color_table_rules")


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


SEMANTIC_DIGEST = _digest(list(MPCAT40))
"""Digest of the mpcat40 name list the grids print (a relabelled set gets another digest)."""


@dataclass(frozen=True)
class ObservationSpec:
    """What a frame and its prompt depend on. Build one with :meth:`from_settings`; store :meth:`to_dict`."""

    camera: CameraConfig
    actions: ActionSpaceConfig
    render: str
    """``full`` (every pixel) or ``sparse`` (a stratified ray sample per cell); ``source`` for frames
    recorded by another tool."""
    sparse_rays: int | None
    sparse_refinement: int | None
    resolutions: tuple[int, ...]
    color_table: str
    """Digest of the colour table (``ColorTable.digest``)."""
    color_table_rules: dict[str, Any]
    """The table itself (``ColorTable.to_dict()``), so a reader can name colours the same way."""
    prompt: PromptConfig
    chunk_size: int = CHUNK_SIZE
    """Actions per sample and per prediction (the action chunk, :data:`pipeline.obs.actions.CHUNK_SIZE`)."""
    semantic_labels: str = SEMANTIC_LABEL_SET
    semantic_digest: str = SEMANTIC_DIGEST
    semantic_source: str = "simulator"
    """Where per-pixel semantics came from: ``simulator``, ``dataset`` (recorded labels) or
    ``model:<hub id or path>`` (a segmentation model mapped to mpcat40). Compared: a model's labels are
    not a simulator's."""
    depth_source: str = "simulator"
    """``simulator``, ``dataset:<feature>/<units per metre>`` or ``none`` (no depth: every cell 0)."""
    backend: str = ""
    agent: AgentConfig | None = None
    """Recorded, not compared: the agent body eval defaults to (it shapes motion, not observations)."""
    noise: NoiseConfig | None = None
    version: int = SPEC_VERSION
    overrides: tuple[str, ...] = field(default=(), compare=False)
    """Spec keys a run deliberately let differ (recorded where it happened)."""

    @classmethod
    def from_settings(
        cls,
        sim: SimConfig,
        resolutions: Sequence[int],
        color_table: ColorTable | None,
        prompt: PromptConfig,
        noise: NoiseConfig | None = None,
    ) -> ObservationSpec:
        """The spec of frames rendered with ``sim`` (presets resolved) and grids / prompts made with the
        rest; ``color_table`` None is the shipped table."""
        table = color_table or DEFAULT_COLOR_TABLE
        sparse = sim.render == "sparse"
        return cls(
            camera=sim.camera,
            actions=sim.actions,
            render=sim.render,
            sparse_rays=sim.sparse_rays if sparse else None,
            sparse_refinement=sim.sparse_refinement if sparse else None,
            resolutions=tuple(sorted(set(resolutions), reverse=True)),
            color_table=table.digest,
            color_table_rules=table.to_dict(),
            prompt=prompt,
            backend=sim.backend,
            agent=sim.agent,
            noise=noise if noise is not None and noise.active else None,
        )

    def with_changes(self, **changes: Any) -> ObservationSpec:
        """A copy with fields replaced (e.g. the prompt a model was trained with, the noise applied)."""
        return dataclasses.replace(self, **changes)

    def sim_config(self) -> SimConfig:
        """Simulator settings that reproduce these observations (eval's default when it names none)."""
        return SimConfig(
            backend=self.backend if self.backend in BACKENDS else SimConfig.backend,
            camera=self.camera,
            agent=self.agent or AgentConfig(),
            actions=self.actions,
            render="sparse" if self.render == "sparse" else "full",
            sparse_rays=self.sparse_rays or SimConfig.sparse_rays,
            sparse_refinement=self.sparse_refinement or SimConfig.sparse_refinement,
        )

    def color_table_object(self) -> ColorTable:
        """The embedded colour table, rebuilt."""
        return color_table_from_dict(self.color_table_rules, "observation spec: color_table_rules")

    def to_dict(self) -> dict[str, Any]:
        doc = to_dict(self)
        doc["noise"] = None if self.noise is None else to_dict(self.noise)
        doc["resolutions"] = list(self.resolutions)
        doc["overrides"] = list(self.overrides)
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str = "observation_spec") -> ObservationSpec:
        """Rebuild a stored spec, naming the file and key on anything malformed."""
        if not isinstance(doc, Mapping):
            raise PipelineError(f"{where}: expected an object")
        version = doc.get("version")
        if version not in READS_VERSIONS:
            raise PipelineError(
                f"{where}: field 'version': observation spec version {version!r} is not supported "
                f"(this package reads versions {', '.join(map(str, READS_VERSIONS))})"
            )
        try:
            body = dict(doc)
            prompt = prompt_config_from_dict(body.pop("prompt"), f"{where}: prompt")
            noise_doc = body.pop("noise", None)
            noise = None if noise_doc is None else from_dict(NoiseConfig, noise_doc, f"{where}.noise")
            camera = from_dict(CameraConfig, body.pop("camera"), f"{where}.camera")
            actions = from_dict(ActionSpaceConfig, body.pop("actions"), f"{where}.actions")
            agent_doc = body.pop("agent", None)
            agent = None if agent_doc is None else from_dict(AgentConfig, agent_doc, f"{where}.agent")
            body["resolutions"] = tuple(int(r) for r in body["resolutions"])
            body["overrides"] = tuple(body.get("overrides", ()))
            body.setdefault("chunk_size", LEGACY_CHUNK_SIZE)
            body["version"] = SPEC_VERSION
            return cls(camera=camera, actions=actions, agent=agent, prompt=prompt, noise=noise, **body)
        except KeyError as exc:
            raise PipelineError(f"{where}: missing field {exc.args[0]!r}") from None
        except TypeError as exc:
            raise PipelineError(f"{where}: malformed ({exc})") from None

    def flat(self) -> dict[str, Any]:
        """The compared settings as dotted keys (``actions.turn_deg``, ``prompt.style``, ...)."""
        out: dict[str, Any] = {}

        def walk(prefix: str, value: Any) -> None:
            if isinstance(value, dict):
                for k, v in value.items():
                    walk(f"{prefix}.{k}" if prefix else k, v)
            else:
                out[prefix] = value

        doc = {k: v for k, v in self.to_dict().items() if k not in (*_NOT_COMPARED, "overrides")}
        walk("", doc)
        return out

    def differences(self, other: ObservationSpec) -> list[tuple[str, Any, Any]]:
        """``(key, mine, theirs)`` for every compared setting that differs, in key order."""
        a, b = self.flat(), other.flat()
        return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def allowed(key: str, allow: Iterable[str]) -> bool:
    """Whether ``key`` is covered by an override list: an exact key, or a section (``prompt`` covers
    ``prompt.style``)."""
    return any(key == a or key.startswith(f"{a}.") for a in allow)


def check_spec(
    want: ObservationSpec,
    got: ObservationSpec,
    *,
    what: str,
    reference: str,
    key_prefix: str = "",
    allow: Sequence[str] = (),
    hint: str = "",
) -> list[dict[str, Any]]:
    """Refuse ``got`` (the settings of ``what``) unless it equals ``want`` (the spec of ``reference``);
    differences whose key is in ``allow`` pass and are returned as records for the run's summary.

    The message names the first refused key as a config key (``key_prefix`` + spec key, e.g.
    ``eval.sim.actions.turn_deg``) and both values; ``hint`` may name the spec key as ``{key}``."""
    passed = []
    for key, mine, theirs in want.differences(got):
        if allowed(key, allow):
            passed.append({"key": key, reference: mine, what: theirs})
            continue
        name = f"{key_prefix}{config_key(key)}" if key_prefix else key
        raise PipelineError(
            f"{name}: {what} has {theirs!r}, {reference} has {mine!r} (observation spec key {key!r}); "
            f"{(hint or 'they must match').format(key=key)}"
        )
    return passed


_CONFIG_KEYS = {
    "camera": "sim.camera",
    "actions": "sim.actions",
    "render": "sim.render",
    "sparse_rays": "sim.sparse_rays",
    "sparse_refinement": "sim.sparse_refinement",
    "resolutions": "resolutions",
    "color_table": "color_table",
    "semantic_labels": "semantic_labels",
    "semantic_digest": "semantic_labels",
    "prompt": "prompt",
    "semantic_source": "segment",
    "depth_source": "depth_source",
}


def config_key(spec_key: str) -> str:
    """The stage config key a spec key comes from (``actions.turn_deg`` -> ``sim.actions.turn_deg``)."""
    head, _, rest = spec_key.partition(".")
    base = _CONFIG_KEYS.get(head, head)
    return f"{base}.{rest}" if rest else base


def spec_of_manifest(manifest: Mapping[str, Any] | None, where: str) -> ObservationSpec | None:
    """The spec a corpus manifest records; for a version-1 convert manifest written before specs
    existed, the spec rebuilt from its resolved config; None when neither is there (another tool's
    corpus)."""
    if not manifest:
        return None
    if "observation_spec" in manifest:
        return ObservationSpec.from_dict(manifest["observation_spec"], f"{where}: observation_spec")
    cfg = manifest.get("config")
    if manifest.get("stage") != "convert" or not isinstance(cfg, dict) or "sim" not in cfg:
        return None
    sim = from_dict(SimConfig, cfg["sim"], f"{where}: config.sim")
    table = load_color_table(cfg["color_table"]) if cfg.get("color_table") else None
    prompt = prompt_config_from_dict(cfg.get("prompt") or {}, f"{where}: config.prompt")
    return ObservationSpec.from_settings(sim, cfg.get("resolutions", [6, 4, 2]), table, prompt)


def spec_markdown(spec: ObservationSpec) -> str:
    """The spec as a markdown table for dataset and model cards (compared keys, then the recorded ones)."""
    rows = ["| observation spec key | value |", "|---|---|"]
    rows += [f"| `{k}` | `{json.dumps(v)}` |" for k, v in spec.flat().items()]
    rows.append(f"| `backend` (recorded) | `{spec.backend or 'unknown'}` |")
    noise = "none" if spec.noise is None else json.dumps(to_dict(spec.noise), sort_keys=True)
    rows.append(f"| `noise` (recorded) | `{noise}` |")
    return "\n".join(rows)
