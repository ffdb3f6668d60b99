"""The ``habitat`` backend: the Simulator protocol on habitat-sim (installed by the user: conda, an own
build, or the wheel ``scripts/install.sh`` finds in ``../shared/habitat/``).

A thin wrapper over habitat-sim's Python API (habitat_sim/simulator.py, habitat_sim/agent/agent.py,
habitat_sim/nav/greedy_geodesic_follower.py in facebookresearch/habitat-sim), checked against 0.3.3:

* one pinhole camera spec per sensor (colour, depth, semantic) at the configured resolution / HFOV /
  height; an action space with the configured forward and turn amounts;
* the MP3D scene dataset config (``sim.scene_dataset_config``, else the nearest
  ``*.scene_dataset_config.json`` at or above the scene's folder): without it habitat-sim >= 0.2 puts the
  semantic mesh in the wrong frame;
* a scene without a ``.navmesh`` (the demo) gets one baked for the configured agent with VLN-CE's
  settings, cached by scene content and settings (``$SOLNAV_CACHE`` or ``~/.cache/solnav-pipeline``);
* steps through ``Agent.act`` (habitat's navmesh collision and sliding, no rendering), geodesics from
  ``pathfinder.find_path``, expert actions from ``GreedyGeodesicFollower``;
* semantic ids map to mpcat40 through ``sim.semantic_scene`` (``obj.semantic_id`` ->
  ``obj.category.name()``, the ``.house`` file's mpcat40 name).

Sparse mode renders the full frame and keeps the same stratified pixels as the mesh backend, so both
backends hand the grid extractor the same kind of image.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.obs.semantics import MPCAT40, MPCAT40_INDEX, normalize_category
from solnav.pipeline.sim.base import (
    Observation,
    Pose,
    SimConfig,
    clip_depth,
    quaternion_from_yaw,
    yaw_from_quaternion,
)
from solnav.pipeline.sim.mesh import _stratified
from solnav.pipeline.sim.scene_io import UNLABELED, VOID, find_dataset_config, scene_files

log = logging.getLogger(__name__)

_KEYS = {Action.MOVE_FORWARD: "move_forward", Action.TURN_LEFT: "turn_left", Action.TURN_RIGHT: "turn_right"}
_FROM_KEY = {v: k for k, v in _KEYS.items()}
NAVMESH_VERSION = 1
"""Bumped when the baking settings below change, so stale cached navmeshes are not reused."""
MAX_CLIMB = 0.2
"""VLN-CE's (habitat-lab v0.1.7) navmesh agent_max_climb, also habitat-sim's default."""
MAX_SLOPE = 45.0
"""VLN-CE's agent_max_slope (degrees)."""
CELL_HEIGHT = 0.01
"""Recast's vertical cell (habitat's default 0.2): the navmesh surface sits up to one cell above the
floor, and the agent (so its camera) rides on it; 0.2 put the demo's agent 0.15 m up, 0.01 puts it 1 cm
up at the same baking time."""


def import_habitat_sim() -> Any:
    """habitat_sim (its log quiet unless the user set MAGNUM_LOG / HABITAT_SIM_LOG), or a SetupError
    that says how to get it."""
    os.environ.setdefault("MAGNUM_LOG", "quiet")
    os.environ.setdefault("HABITAT_SIM_LOG", "quiet")
    try:
        import habitat_sim
    except ImportError as exc:
        raise SetupError(
            f"sim.backend 'habitat': habitat_sim is not importable ({exc}); install habitat-sim with conda "
            "(see docs/simulators.md) or use backend 'mesh'"
        ) from exc
    return habitat_sim


def gpu_device(requested: int) -> int:
    """The EGL device to ask for. habitat-sim aborts the process (no exception) when asked for CUDA
    device N on a machine without an NVIDIA driver; there -1 picks the software device (Mesa llvmpipe)."""
    if requested >= 0 and not any(Path("/proc/driver/nvidia/gpus").glob("*")):
        return -1
    return requested


def _cache_dir() -> Path:
    return Path(os.environ.get("SOLNAV_CACHE") or Path.home() / ".cache" / "solnav-pipeline") / "navmesh"


class HabitatSimulator:
    """:class:`~pipeline.sim.base.Simulator` on habitat-sim."""

    def __init__(self, config: SimConfig):
        self.config = config
        self.hs = import_habitat_sim()
        self._sim: Any = None
        self._scene: str | None = None
        self._lut = np.zeros(1, dtype=np.int32)
        self._followers: dict[float, Any] = {}
        self.navmesh_path: Path | None = None
        """The navmesh in use when it was baked here (None: the scene's own ``.navmesh``)."""

    # ------------------------------------------------------------------------------------ configuration
    def _sensor(self, uuid: str, kind: Any) -> Any:
        import magnum as mn

        cam = self.config.camera
        spec = self.hs.CameraSensorSpec()
        spec.sensor_subtype = self.hs.SensorSubType.PINHOLE
        spec.hfov = mn.Deg(cam.hfov_deg)
        spec.uuid = uuid
        spec.sensor_type = kind
        spec.resolution = mn.Vector2i(cam.height, cam.width)
        spec.position = mn.Vector3(0.0, cam.sensor_height, 0.0)
        return spec

    def dataset_config(self, scene: Path) -> Path | None:
        """``sim.scene_dataset_config``, else one found at or above the scene's folder."""
        if self.config.scene_dataset_config is not None:
            path = Path(self.config.scene_dataset_config)
            if not path.is_file():
                raise PipelineError(f"sim.scene_dataset_config: {path} not found")
            return path
        return find_dataset_config(scene)

    def _configuration(self, scene: Path) -> Any:
        hs, cfg = self.hs, self.config
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = str(scene)
        dataset = self.dataset_config(scene)
        if dataset is None and scene_files(scene)[1].is_file():
            raise PipelineError(
                f"{scene}: no *.scene_dataset_config.json at or above the scene's folder and "
                "sim.scene_dataset_config unset; habitat-sim would mis-place the semantic mesh. Put "
                "habitat's mp3d.scene_dataset_config.json at the dataset root (docs/simulators.md)"
            )
        if dataset is not None:
            sim_cfg.scene_dataset_config_file = str(dataset)
        sim_cfg.gpu_device_id = gpu_device(cfg.gpu_device_id)
        sim_cfg.allow_sliding = cfg.agent.allow_sliding
        sim_cfg.enable_physics = False
        agent = hs.agent.AgentConfiguration()
        agent.height = cfg.agent.height
        agent.radius = cfg.agent.radius
        agent.sensor_specifications = [
            self._sensor("rgb", hs.SensorType.COLOR),
            self._sensor("depth", hs.SensorType.DEPTH),
            self._sensor("semantic", hs.SensorType.SEMANTIC),
        ]
        spec, act = hs.agent.ActionSpec, hs.agent.ActuationSpec
        agent.action_space = {
            "move_forward": spec("move_forward", act(amount=cfg.actions.forward_m)),
            "turn_left": spec("turn_left", act(amount=cfg.actions.turn_deg)),
            "turn_right": spec("turn_right", act(amount=cfg.actions.turn_deg)),
        }
        return hs.Configuration(sim_cfg, [agent])

    def navmesh_settings(self) -> Any:
        """VLN-CE's navmesh settings for the configured agent (habitat's defaults otherwise: 5 cm cells), with
        a finer vertical cell (:data:`CELL_HEIGHT`)."""
        settings = self.hs.NavMeshSettings()
        settings.set_defaults()
        settings.agent_radius = self.config.agent.radius
        settings.agent_height = self.config.agent.height
        settings.agent_max_climb = MAX_CLIMB
        settings.agent_max_slope = MAX_SLOPE
        settings.cell_height = CELL_HEIGHT
        settings.include_static_objects = False
        return settings

    def _navmesh_cache(self, scene: Path) -> Path:
        """Cache path keyed by the scene mesh's bytes and the baking settings."""
        h = hashlib.sha256(scene.read_bytes())
        a = self.config.agent
        key = f"v{NAVMESH_VERSION} r{a.radius} h{a.height} c{MAX_CLIMB} s{MAX_SLOPE} ch{CELL_HEIGHT}"
        h.update(key.encode())
        return _cache_dir() / f"{scene.stem}-{h.hexdigest()[:16]}.navmesh"

    def _ensure_navmesh(self, scene: Path) -> None:
        """Load the cached navmesh for this scene and agent, or bake and cache one. The baked mesh also
        covers the tops of roofs and tall furniture (islands no floor pose reaches); queries snap at
        the pose's own height, so they never land there."""
        pf = self._sim.pathfinder
        path = self._navmesh_cache(scene)
        if path.is_file() and pf.load_nav_mesh(str(path)):
            self.navmesh_path = path
            return
        if not self._sim.recompute_navmesh(pf, self.navmesh_settings()):
            raise PipelineError(f"{scene}: habitat-sim could not build a navmesh")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            pf.save_nav_mesh(str(tmp))
            tmp.replace(path)
        except OSError as exc:  # a read-only cache only costs the rebake
            log.warning("navmesh cache %s not writable: %s", path, exc)
        self.navmesh_path = path

    def open_scene(self, scene_path: Path) -> None:
        p = Path(scene_path)
        if not p.is_file():
            raise PipelineError(f"{p}: scene mesh not found")
        if self._scene == str(p):
            return
        conf = self._configuration(p)
        if self._sim is None:
            self._sim = self.hs.Simulator(conf)
        else:
            self._sim.reconfigure(conf)
        self._scene = str(p)
        self._followers.clear()
        self.navmesh_path = None
        if not self._sim.pathfinder.is_loaded:
            self._ensure_navmesh(p)
        self._lut = self._semantic_lut()

    def _semantic_lut(self) -> np.ndarray:
        """Rendered semantic id -> mpcat40 index (id 0 with no object, and unknown ids: ``void``)."""
        scene = self._sim.semantic_scene
        objects = [o for o in (scene.objects if scene is not None else []) if o is not None]
        lut = np.full(max((o.semantic_id for o in objects), default=0) + 1, VOID, dtype=np.int32)
        for o in objects:
            name = normalize_category(o.category.name()) if o.category is not None else "unlabeled"
            lut[o.semantic_id] = MPCAT40_INDEX.get(name, UNLABELED)
        return lut

    def _require(self) -> Any:
        if self._sim is None:
            raise PipelineError("simulator: no scene open (call open_scene first)")
        return self._sim

    # ------------------------------------------------------------------------------------------- pose
    def set_pose(self, pose: Pose) -> None:
        sim = self._require()
        p = np.asarray(pose.position, dtype=np.float32).reshape(3)
        if not sim.pathfinder.is_navigable(p):
            raise PipelineError(
                f"{Path(self._scene or '').name}: pose position {p.round(4).tolist()} yaw {pose.yaw:.4f} "
                "is off the navigable area (habitat navmesh)"
            )
        self.place(pose)

    def place(self, pose: Pose) -> None:
        from habitat_sim.utils.common import quat_from_coeffs

        state = self.hs.AgentState()
        state.position = np.asarray(pose.position, dtype=np.float32).reshape(3)
        state.rotation = quat_from_coeffs(quaternion_from_yaw(pose.yaw))
        self._require().get_agent(0).set_state(state, reset_sensors=True)

    def get_pose(self) -> Pose:
        from habitat_sim.utils.common import quat_to_coeffs

        state = self._require().get_agent(0).get_state()
        return Pose(
            np.asarray(state.position, dtype=np.float64), yaw_from_quaternion(quat_to_coeffs(state.rotation))
        )

    def is_navigable(self, p: np.ndarray) -> bool:
        return bool(self._require().pathfinder.is_navigable(np.asarray(p, dtype=np.float32)))

    # ----------------------------------------------------------------------------------------- actions
    def step(self, action: Action) -> bool:
        """``Agent.act``: habitat's navmesh step filter (sliding per config), without rendering."""
        a = Action(int(action))
        if a == Action.STOP:
            return False
        return bool(self._require().get_agent(0).act(_KEYS[a]))

    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        path = self.hs.ShortestPath()
        path.requested_start = np.asarray(a, dtype=np.float32)
        path.requested_end = np.asarray(b, dtype=np.float32)
        if not self._require().pathfinder.find_path(path):
            return math.inf
        return float(path.geodesic_distance)

    def greedy_action(self, goal: np.ndarray, goal_radius: float) -> Action:
        sim = self._require()
        key = round(float(goal_radius), 6)
        if key not in self._followers:
            self._followers[key] = self.hs.GreedyGeodesicFollower(
                sim.pathfinder, sim.get_agent(0), goal_radius=goal_radius, stop_key="stop",
                forward_key="move_forward", left_key="turn_left", right_key="turn_right",
            )  # fmt: skip
        try:
            nxt = self._followers[key].next_action_along(np.asarray(goal, dtype=np.float32))
        except self.hs.errors.GreedyFollowerError:
            return Action.STOP
        return _FROM_KEY.get(nxt, Action.STOP)

    # ------------------------------------------------------------------------------------------ render
    def render(self) -> Observation:
        obs = self._require().get_sensor_observations()
        cam = self.config.camera
        rgb = np.asarray(obs["rgb"])[..., :3].astype(np.uint8)
        depth = clip_depth(obs["depth"], cam)
        ids = np.asarray(obs["semantic"]).astype(np.int64)
        lut = self._lut
        sem = np.where(ids < len(lut), lut[np.clip(ids, 0, len(lut) - 1)], VOID).astype(np.int32)
        sparse = self.config.render == "sparse"
        if sparse:
            L, k = self.config.sparse_refinement, self.config.sparse_rays
            ix = np.ix_(_stratified(cam.height, L, k), _stratified(cam.width, L, k))
            rgb, depth, sem = rgb[ix], depth[ix], sem[ix]
        return Observation(rgb=rgb, depth=depth, semantic=sem, semantic_table=MPCAT40, sparse=sparse)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
        self._sim = None
        self._scene = None


# ------------------------------------------------------------------------------------------- probe
PROBE_TIMEOUT = 180.0


def _probe_child(scene: str) -> None:
    """Render one 64 x 64 frame of ``scene``; print the outcome as ``PROBE {json}``."""
    import time

    from solnav.pipeline.sim.base import CameraConfig

    t0 = time.perf_counter()
    cam = CameraConfig(64, 64, 90.0, 1.25, 0.0, 10.0)
    sim = HabitatSimulator(SimConfig(backend="habitat", render="full", camera=cam))
    sim.open_scene(Path(scene))
    start = sim._require().pathfinder.snap_point(np.array([0.0, 0.0, 0.0], dtype=np.float32))
    sim.set_pose(Pose(np.asarray(start, dtype=np.float64), 0.0))
    o = sim.render()
    sim.close()
    ok = bool(np.ptp(o.rgb) > 0 and (o.depth > 0).mean() > 0.9 and len(np.unique(o.semantic)) > 1)
    info = {
        "render": "ok" if ok else "blank frame",
        "gpu_device_id": gpu_device(SimConfig().gpu_device_id),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print("PROBE " + json.dumps(info), flush=True)


def probe(scene: Path, timeout: float = PROBE_TIMEOUT) -> dict[str, Any]:
    """habitat-sim's version, the OpenGL renderer it gets and whether a tiny render of ``scene`` (a
    one-room demo house: ``pipeline doctor``) works. Runs in a child process (a failed GL context aborts
    the process; the first simulator takes 10-15 s)."""
    try:
        hs = import_habitat_sim()
    except PipelineError as exc:
        return {"version": None, "render": f"unavailable: {exc}"}
    info: dict[str, Any] = {"version": getattr(hs, "__version__", "unknown")}
    code = f"from solnav.pipeline.sim.habitat import _probe_child; _probe_child({str(scene)!r})"
    env = dict(os.environ, MAGNUM_LOG="default", HABITAT_SIM_LOG="quiet")
    try:
        r = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return {**info, "render": f"failed: no frame within {timeout:.0f} s"}
    out = r.stdout + r.stderr
    for key, pattern in (("renderer", r"^Renderer: (.*)$"), ("opengl", r"^OpenGL version: (.*)$")):
        m = re.search(pattern, out, re.M)
        info[key] = m.group(1).strip() if m else None
    m = re.search(r"^PROBE (.*)$", out, re.M)
    if m is None:
        tail = " | ".join(out.strip().splitlines()[-2:])
        return {**info, "render": f"failed (exit {r.returncode}): {tail}"}
    return {**info, **json.loads(m.group(1))}
