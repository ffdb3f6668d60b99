"""``pipeline inspect OUT``: one sample as text (its prompt), as the JSON ``pipeline prompt`` reads, and as
a picture.

The sample is a mid-episode one by default (step 0's history panels all repeat the first frame). The
prompt follows the corpus reader's rule: the stored one, or rendered from the stored frames (with the
row's recorded noise) when the corpus was written with ``--no-prompt``. ``--json`` writes the grids the
prompt shows (after the row's noise), its prompt config and the actions before the step, so
``pipeline prompt FILE`` gives the same bytes.

The picture: when the scene files are available (``--scenes``), the frame re-rendered through the corpus's
observation spec at its stored pose (RGB with the current grid drawn over it, and depth); then one column
per prompt block (oldest first, labelled with the block's time step and the episode step it shows) with
three rows: semantic classes (the mpcat40 palette), depth (metres) and colour names (each painted with the
mean RGB of the pixels the colour table gives that name). The full instruction is wrapped above.
"""

from __future__ import annotations

import json
import textwrap
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import MANIFEST, Corpus, FrameStore, row_noise
from solnav.pipeline.episodes import inside
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import ACTION_NAMES
from solnav.pipeline.obs.grids import frame_to_json
from solnav.pipeline.obs.noise import apply_noise
from solnav.pipeline.obs.prompt import PromptConfig, action_steps, frame_steps, shown_frames
from solnav.pipeline.shards import write_text_atomic

MPCAT40_HEX: dict[str, str] = {
    "void": "#ffffff", "wall": "#aec7e8", "floor": "#708090", "chair": "#98df8a", "door": "#c5b0d5",
    "table": "#ff7f0e", "picture": "#d62728", "cabinet": "#1f77b4", "cushion": "#bcbd22",
    "window": "#ff9896", "sofa": "#2ca02c", "bed": "#e377c2", "curtain": "#de9ed6",
    "chest_of_drawers": "#9467bd", "plant": "#8ca252", "sink": "#843c39", "stairs": "#9edae5",
    "ceiling": "#9c9ede", "toilet": "#e7969c", "stool": "#637939", "towel": "#8c564b",
    "mirror": "#dbdb8d", "tv_monitor": "#d6616b", "shower": "#cedb9c", "column": "#e7ba52",
    "bathtub": "#393b79", "counter": "#a55194", "fireplace": "#ad494a", "lighting": "#b5cf6b",
    "beam": "#5254a3", "railing": "#bd9e39", "shelving": "#c49c94", "blinds": "#f7b6d2",
    "gym_equipment": "#6b6ecf", "seating": "#ffbb78", "board_panel": "#c7c7c7", "furniture": "#8c6d31",
    "appliances": "#e7cb94", "clothes": "#ce6dbd", "objects": "#17becf", "misc": "#7f7f7f",
    "unlabeled": "#000000",
}  # fmt: skip
"""The mpcat40 colours of Matterport3D's ``metadata/mpcat40.tsv`` (its ``hex`` column), which habitat's
and MP3D's semantic visualisations use, so a picture reads like the ones users know."""

COLUMNS_PER_STRIP = 10
"""Prompt blocks per strip of the picture (18 history blocks + the current one wrap onto two strips)."""


def find_sample(corpus: Corpus, sample_id: str | None, step: int | None = None) -> dict[str, Any]:
    """The sample row: ``sample_id``'s (default: the first episode's), at ``step`` (default: the given
    sample's step, or the middle of the first episode)."""
    row = _row(corpus, sample_id) if sample_id is not None else _first(corpus)
    want = step if step is not None else (int(row["step"]) if sample_id else int(row["episode_length"]) // 2)
    if want == int(row["step"]):
        return row
    last = int(row["episode_length"])
    if not 0 <= want <= last:
        raise PipelineError(f"--step: episode {row['episode_id']} has steps 0..{last}, got {want}")
    base = str(row["sample_id"]).split("#", 1)[0].rsplit("/", 1)[0]
    return _row(corpus, f"{base}/{want}")


def _first(corpus: Corpus) -> dict[str, Any]:
    for split in corpus.splits:
        for f in corpus.sample_files(split):
            rows = next(corpus.sample_groups(f), [])
            if rows:
                return rows[0]
    raise PipelineError(f"{corpus.root}: no samples")


def _row(corpus: Corpus, sample_id: str) -> dict[str, Any]:
    row = corpus.find_sample(sample_id)
    if row is not None:
        return row
    raise PipelineError(f"{corpus.root}: sample {sample_id!r} not found (ids look like 'train/12/0')")


def prompt_input(corpus: Corpus, row: dict[str, Any], cfg: PromptConfig, store: FrameStore) -> dict[str, Any]:
    """The sample in ``pipeline prompt``'s input format: the grids each block shows (after the row's
    recorded noise), the prompt config and the actions taken before the step."""
    key, step = row["frames_key"], int(row["step"])
    frames = shown_frames([store.frame(key, s) for s in frame_steps(step, cfg)], cfg)
    drawn = row_noise(row, str(corpus.root))
    if drawn is not None:
        frames = apply_noise(frames, drawn[0], drawn[1])
    doc: dict[str, Any] = {
        "sample_id": row["sample_id"],
        "instruction": row["instruction"],
        "frames": [frame_to_json(f) for f in frames],
        "config": to_dict(cfg),
    }
    if cfg.prev_actions:
        doc["actions"] = store.actions(key, action_steps(step, cfg))
    return doc


def inspect_sample(
    out_dir: str | Path,
    sample_id: str | None = None,
    png: str | Path | None = None,
    *,
    step: int | None = None,
    json_out: str | Path | None = None,
    scenes: str | Path | None = None,
) -> str:
    """Text view of one sample (ids, actions, frame steps, prompt); writes the prompt input to
    ``json_out`` and draws the sample to ``png`` if given."""
    if scenes is not None and png is None:
        raise PipelineError("--scenes: draws the re-rendered frame into the picture; give --png too")
    corpus = Corpus.open(out_dir)
    row = find_sample(corpus, sample_id, step)
    cfg = corpus.prompt_config or PromptConfig(style=row["prompt_style"] or "paper")
    store = corpus.frames(sorted(cfg.resolutions() | {6}), [row["split"]])
    steps = frame_steps(int(row["step"]), cfg)
    prompt = corpus.prompt(row, cfg, store)
    source = "stored" if prompt == row["prompt"] else "rendered from frames"
    acts = ", ".join(f"{a} {ACTION_NAMES[a]}" for a in row["actions"])
    head = [
        f"sample      {row['sample_id']}  ({row['dataset']} {row['split']}, scene {row['scene']})",
        f"episode     {row['episode_id']}  trajectory {row['trajectory_id']}  language {row['language']}",
        f"step        {row['step']} of {row['episode_length']}",
        f"actions     [{acts}]",
        f"frames      {row['frames_key']} steps {steps}",
        f"prompt      style {cfg.style}, {len(prompt)} chars, {source}",
    ]
    view = render_view(corpus, row, Path(scenes)) if scenes is not None else None  # may refuse: first
    if json_out is not None:
        text = json.dumps(prompt_input(corpus, row, cfg, store), indent=1) + "\n"
        write_text_atomic(Path(json_out), text)
        head.append(f"json        {json_out}  (pipeline prompt {json_out} reproduces the prompt)")
    if png is not None:
        draw_sample([store.frame(row["frames_key"], s) for s in steps], steps, cfg, row, Path(png), view)
        head.append(f"picture     {png}")
    return "\n".join(head) + "\n\n" + prompt


def render_view(corpus: Corpus, row: dict[str, Any], scenes: Path) -> Any:
    """The sample's frame re-rendered through the corpus's observation spec at its stored pose (full
    frame), from the scene files under ``scenes`` (the convert job's ``scenes`` root)."""
    from solnav.pipeline.sim import make_simulator

    if corpus.spec is None:
        raise PipelineError(f"{corpus.root}: records no observation spec; cannot re-render its frames")
    glb = _scene_file(corpus, str(row["scene"]), scenes)
    pose = _pose(corpus, row)
    sim = make_simulator(replace(corpus.spec.sim_config(), render="full"))
    try:
        sim.open_scene(glb)
        sim.set_pose(pose)
        return sim.render()
    finally:
        sim.close()


def _scene_file(corpus: Corpus, scene: str, scenes: Path) -> Path:
    """The scene's ``.glb`` under ``scenes``, by the input names the manifest records."""
    for entry in (corpus.manifest or {}).get("inputs", []):
        path = str(entry.get("path", ""))
        if path.endswith(f"/{scene}.glb"):
            rel = path.removeprefix("scenes/")
            found = Path(path) if Path(path).is_absolute() else scenes / rel
            if not inside(found, scenes):
                raise PipelineError(
                    f"{corpus.root / MANIFEST}: scene file {path!r} is outside --scenes {scenes}"
                )
            if found.is_file():
                return found
            raise PipelineError(f"--scenes: {found} not found (the corpus was rendered from {path})")
    raise PipelineError(f"{corpus.root / MANIFEST} names no scene file for scene {scene!r}")


def _pose(corpus: Corpus, row: dict[str, Any]) -> Any:
    from solnav.pipeline.sim.base import Pose

    r = corpus.frame_row(str(row["split"]), row["frames_key"], int(row["step"]), ["position", "yaw"])
    if r is not None:
        return Pose(np.asarray(r["position"], dtype=np.float64), float(r["yaw"]))
    raise PipelineError(f"{corpus.root}: no frame {row['frames_key']} step {row['step']}")


def _color_rgb(names: set[str]) -> dict[str, tuple[float, float, float]]:
    """Mean RGB of the colour cube points the default table gives each name (a faithful swatch)."""
    from solnav.pipeline.obs.colors import DEFAULT_COLOR_TABLE as ct

    axis = np.arange(4, 256, 8, dtype=np.uint8)
    cube = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    idx = ct.name_indices(cube.reshape(1, -1, 3)).ravel()
    out = {}
    for name in names:
        if name in ct.names:
            sel = cube[idx == ct.names.index(name)]
            if len(sel):
                out[name] = tuple((sel.mean(axis=0) / 255.0).tolist())
    return out


def _hex_rgb(name: str) -> tuple[float, float, float]:
    h = MPCAT40_HEX.get(name, "#000000")
    return tuple(int(h[i : i + 2], 16) / 255.0 for i in (1, 3, 5))  # type: ignore[return-value]


def _blocks(seq: list[Any], cfg: Any) -> list[tuple[int, str, Any]]:
    """(time offset, block kind, the grid it shows) per prompt block, oldest first."""
    from solnav.pipeline.obs.grids import downsample_grid

    layout = cfg.layout()
    out = []
    for b, ((kind, n), frame) in enumerate(zip(layout, seq, strict=True)):
        from_grid6 = cfg.history_from == "grid6" and n != 6
        out.append((b - (len(layout) - 1), kind, downsample_grid(frame[6], n) if from_grid6 else frame[n]))
    return out


def _draw_view(fig: Any, spec: Any, view: Any, n: int) -> None:
    """RGB with the current n x n grid drawn over it, and depth, side by side."""
    ax_rgb, ax_depth = fig.add_subplot(spec[0]), fig.add_subplot(spec[1])
    h, w = view.rgb.shape[:2]
    ax_rgb.imshow(view.rgb)
    for i in range(1, n):
        ax_rgb.axhline(i * h // n - 0.5, color="white", lw=0.8)
        ax_rgb.axvline(i * w // n - 0.5, color="white", lw=0.8)
    ax_rgb.set_title(f"RGB, {n}x{n} grid", fontsize=9)
    im = ax_depth.imshow(view.depth, cmap="magma_r")
    ax_depth.set_title("depth (m)", fontsize=9)
    fig.colorbar(im, ax=ax_depth, fraction=0.046)
    for ax in (ax_rgb, ax_depth):
        ax.set_xticks([])
        ax.set_yticks([])


def draw_sample(
    seq: list[Any], steps: list[int], cfg: Any, row: dict[str, Any], png: Path, view: Any = None
) -> None:
    """Draw the sample: the re-rendered view (if any), then the prompt's blocks in strips of
    semantic / depth / colour rows, one column per block."""
    try:
        import matplotlib
    except ImportError:
        raise PipelineError("--png: drawing needs matplotlib: pip install 'solnav-pipeline[plot]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    grids = _blocks(seq, cfg)
    order = list(MPCAT40_HEX)
    sem_names = sorted({x for _, _, g in grids for x in g.semantic.flat}, key=lambda x: order.index(x))
    col_names = {c for _, _, g in grids for c in g.color.flat}
    swatch = _color_rgb(col_names)
    vmax = max(float(g.depth.max()) for _, _, g in grids) or 1.0
    numbered = list(enumerate(grids))
    strips = [numbered[i : i + COLUMNS_PER_STRIP] for i in range(0, len(grids), COLUMNS_PER_STRIP)]
    top = 3.6 if view is not None else 0.0
    fig = plt.figure(figsize=(13, 1.6 + top + 3.3 * len(strips)))
    outer = fig.add_gridspec(1 + len(strips), 1, height_ratios=[max(top, 0.01)] + [3.3] * len(strips))
    if view is not None:
        _draw_view(fig, outer[0].subgridspec(1, 2), view, cfg.layout()[-1][1])
    for s, strip in enumerate(strips):
        cells = outer[1 + s].subgridspec(3, COLUMNS_PER_STRIP, wspace=0.08, hspace=0.08)
        for c, (b, (k, kind, g)) in enumerate(strip):
            sem = np.array([[_hex_rgb(x) for x in r] for r in g.semantic])
            col = np.array([[swatch.get(x, (0.5, 0.5, 0.5)) for x in r] for r in g.color])
            for r, (img, kw) in enumerate(
                ((sem, {}), (g.depth, {"cmap": "magma_r", "vmin": 0.0, "vmax": vmax}), (col, {}))
            ):
                ax = fig.add_subplot(cells[r, c])
                ax.imshow(img, interpolation="nearest", **kw)
                ax.set_xticks([])
                ax.set_yticks([])
                if c == 0:
                    ax.set_ylabel(("semantic", "depth (m)", "colour")[r], fontsize=8)
                if r == 0:
                    ax.set_title(f"t{k}, step {steps[b]}\n{kind.lower()} {g.n}x{g.n}", fontsize=7)
    handles = [Patch(color=_hex_rgb(x), label=x) for x in sem_names]
    handles += [Patch(color=swatch.get(x, (0.5, 0.5, 0.5)), label=f"colour: {x}") for x in sorted(col_names)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=7, frameon=False)
    acts = " ".join(ACTION_NAMES[a] for a in row["actions"])
    title = textwrap.fill(f"{row['sample_id']}: {row['instruction']}", 150)
    fig.suptitle(f"{title}\nnext actions: {acts}", fontsize=9)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
