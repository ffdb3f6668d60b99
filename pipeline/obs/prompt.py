"""Prompt rendering: a sequence of frames' grids + an instruction -> the SOL-Nav prompt text.

Everything that knows the format of a prompt lives here: the registered **styles** (headers, cell format,
block order), the **segments** a rendered prompt is made of (so truncation drops whole history blocks
by their span, never by regexes elsewhere), the **template** that renders the observation once and fills
in each instruction, and the **parts** of a prompt (grids of a frame group, a field, the instruction,
the previous actions) that the reading ablation replaces with another sample's.

Styles:

- ``paper`` (default): byte-exact to the paper's listing (``tests/data/paper_example_prompt.txt``),
  including the trailing space after ``### Task Instruction:``.
- ``solnav_code``: the reference code's text; header ``### Structured Obervation:`` (sic),
  ``### Task Instruction:`` without the trailing space, and no newline after the instruction (its
  ``build_multires_prompt`` joins the parts with newlines; DaojiePENG/sol-nav,
  ``sol_nav/utils/text_builder.py``); otherwise identical.
- ``compact``: token-lean for small encoders (512 word pieces): no system text, instruction first,
  grids newest first (so truncation drops the oldest history), one line per grid, depth with one
  decimal, names with spaces instead of underscores.
- ``lean``: fewer tokens still: like ``compact``, but one line per field of a grid with the cells
  space-separated (``t0 semantic: wall door / ...``, ``t0 depth: 23 31 / ...``).

A new style is a :class:`PromptStyle` subclass passed to :func:`register_style`; nothing else changes.

Layout (``PromptConfig``): ``n_long`` long frames at ``long`` x ``long``, then ``n_short`` short frames at
``short`` x ``short``, then the current frame at ``current`` x ``current``; labels ``[Time Step -k]``
count blocks back from the current one. ``frame_steps`` says which episode steps those blocks show.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import ACTION_NAMES, to_action
from solnav.pipeline.obs.grids import Frame, Grid, downsample_grid, frame_from_json
from solnav.pipeline.obs.noise import MASK_TOKEN

HISTORY_FROM = ("pixels", "grid6")
DEPTH_FORMATS = ("metres", "decimetres")

SYSTEM_TEXT = (
    "### System Description:\n"
    "You are a robot that can turn left or right by a specific degree, move forward a certain distance, "
    "or stop. You must decide your next action based on the following sequence of time-stamped "
    "Observation Grids and the Task Instruction.\n\n"
)


@dataclass
class PromptConfig:
    """Prompt style, history layout and the paper's ablation toggles."""

    style: str = "paper"
    current: int = 6
    short: int = 4
    n_short: int = 2
    long: int = 2
    n_long: int = 16
    history: bool = True
    depth: bool = True
    semantic: bool = True
    color: bool = True
    history_from: str = "pixels"
    """``pixels``: each grid as extracted (the paper); ``grid6``: every grid below 6x6 is downsampled
    from the frame's 6x6 grid, the current one included, as the reference code does."""
    prev_actions: int = 0
    """Not in the paper (0 = the paper's prompt): also show the last ``prev_actions`` actions the agent
    took, oldest first (``none`` before the episode start). The agent knows its own actions when it runs,
    so closed-loop eval renders them too; the grids alone do not show a 15-degree turn at 2x2."""
    depth_format: str = "metres"
    """``metres``: the style's decimals (the paper: ``depth=2.31``); ``decimetres``: a whole number of
    decimetres (``23``), one word piece per value for BERT-style vocabularies (not in the paper)."""

    def __post_init__(self) -> None:
        if self.style not in _STYLES:
            raise PipelineError(
                f"prompt: field 'style': {self.style!r} is not one of {', '.join(prompt_styles())}"
            )
        for name, allowed in (("history_from", HISTORY_FROM), ("depth_format", DEPTH_FORMATS)):
            if getattr(self, name) not in allowed:
                raise PipelineError(
                    f"prompt: field {name!r}: {getattr(self, name)!r} is not one of {', '.join(allowed)}"
                )
        for name in ("current", "short", "long"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise PipelineError(f"prompt: field {name!r}: expected a positive integer, got {v!r}")
        for name in ("n_short", "n_long", "prev_actions"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise PipelineError(f"prompt: field {name!r}: expected an integer >= 0, got {v!r}")
        if not (self.depth or self.semantic or self.color):
            raise PipelineError("prompt: depth, semantic and color are all off: a cell would be empty")

    @property
    def n_frames(self) -> int:
        """Number of frames one prompt shows (history + current)."""
        return 1 + (self.n_long + self.n_short if self.history else 0)

    def layout(self) -> list[tuple[str, int]]:
        """(kind, resolution) per block, oldest first: ``Long`` / ``Short`` / ``Current``."""
        blocks: list[tuple[str, int]] = []
        if self.history:
            blocks += [("Long", self.long)] * self.n_long + [("Short", self.short)] * self.n_short
        return blocks + [("Current", self.current)]

    def resolutions(self) -> set[int]:
        """Grid resolutions a frame must hold for this config (6 alone for ``history_from='grid6'``)."""
        if self.history_from == "grid6":
            return {6}
        return {n for _, n in self.layout()}


def prompt_config_from_dict(doc: Mapping[str, Any], where: str = "prompt") -> PromptConfig:
    """Build a :class:`PromptConfig` from a mapping, naming unknown keys."""
    known = {f.name for f in fields(PromptConfig)}
    unknown = set(doc) - known
    if unknown:
        raise PipelineError(f"{where}: unknown key(s) {sorted(unknown)} (known: {', '.join(sorted(known))})")
    return PromptConfig(**dict(doc))


# --- styles -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """One piece of a rendered prompt: fixed ``text``, a grid ``block`` (``age`` 0 = current, -k = k
    blocks back), the previous ``actions`` line or the ``instruction``."""

    kind: str
    text: str
    age: int | None = None


class PromptStyle:
    """How one style writes a prompt. Subclasses set ``name`` and override what differs; the block order
    and the instruction's place come from :meth:`compose`."""

    name: ClassVar[str]
    obs_header: ClassVar[str] = "### Structured Observation:"
    task_header: ClassVar[str] = "### Task Instruction: "
    after_instruction: ClassVar[str] = "\n"

    def depth_text(self, d: float, cfg: PromptConfig) -> str:
        return f"{d * 10:.0f}" if cfg.depth_format == "decimetres" else f"{d:.2f}"

    def cell(self, d: float, s: str, c: str, i: int, j: int, cfg: PromptConfig) -> str:
        parts = []
        if cfg.depth:
            parts.append(f"depth={self.depth_text(d, cfg)}")
        if cfg.semantic:
            parts.append(f"semantic={s}")
        if cfg.color:
            parts.append(f"color={c}")
        return f"[{i},{j}]: " + ", ".join(parts)

    def rows(self, grid: Grid, cfg: PromptConfig) -> list[list[str]]:
        return [
            [
                self.cell(float(grid.depth[i, j]), grid.semantic[i, j], grid.color[i, j], i, j, cfg)
                for j in range(grid.n)
            ]
            for i in range(grid.n)
        ]

    def block_header(self, age: int, kind: str, n: int, cfg: PromptConfig) -> str:
        """The text a block starts with (unique per block: the history spans of a text are found by it)."""
        return f"[Time Step {age}] {kind} Observation Grid:\n"

    def block_lines(self, n: int, cfg: PromptConfig) -> int:
        """Lines of a block of an n x n grid, its header included."""
        return n + 2

    def block(self, age: int, kind: str, grid: Grid, cfg: PromptConfig) -> str:
        body = "".join("; ".join(r) + "\n" for r in self.rows(grid, cfg))
        return self.block_header(age, kind, grid.n, cfg) + body + "\n"

    def action_name(self, name: str) -> str:
        return name

    def actions_line(self, names: str) -> str:
        return f"### Previous Actions: {names}\n\n"

    def compose(self, blocks: list[Segment], actions: Segment | None, instruction: Segment) -> list[Segment]:
        """The whole prompt, in order: blocks oldest first, then the actions line and the instruction."""
        head = Segment("text", SYSTEM_TEXT + self.obs_header + "\n\n")
        task = Segment("text", self.task_header + "\n")
        tail = [Segment("text", self.after_instruction)] if self.after_instruction else []
        return [head, *blocks, *([actions] if actions else []), task, instruction, *tail]

    def detect(self, text: str) -> bool:
        """Whether ``text`` was rendered in this style."""
        return f"\n{self.obs_header}\n" in text


class PaperStyle(PromptStyle):
    name = "paper"


class SolnavCodeStyle(PromptStyle):
    name = "solnav_code"
    obs_header = "### Structured Obervation:"
    task_header = "### Task Instruction:"
    after_instruction = ""


class CompactStyle(PromptStyle):
    name = "compact"

    def depth_text(self, d: float, cfg: PromptConfig) -> str:
        return f"{d * 10:.0f}" if cfg.depth_format == "decimetres" else f"{d:.1f}"

    def cell(self, d: float, s: str, c: str, i: int, j: int, cfg: PromptConfig) -> str:
        parts = []
        if cfg.depth:
            parts.append(self.depth_text(d, cfg))
        if cfg.semantic:
            parts.append(s.replace("_", " "))
        if cfg.color:
            parts.append(c.replace("_", " "))
        return " ".join(parts)

    def block_header(self, age: int, kind: str, n: int, cfg: PromptConfig) -> str:
        return f"t{age} {n}x{n}: "

    def block_lines(self, n: int, cfg: PromptConfig) -> int:
        return 1

    def block(self, age: int, kind: str, grid: Grid, cfg: PromptConfig) -> str:
        return (
            self.block_header(age, kind, grid.n, cfg)
            + " | ".join(", ".join(r) for r in self.rows(grid, cfg))
            + "\n"
        )

    def action_name(self, name: str) -> str:
        return name.replace("_", " ")

    def actions_line(self, names: str) -> str:
        return f"previous actions: {names}\n"

    def compose(self, blocks: list[Segment], actions: Segment | None, instruction: Segment) -> list[Segment]:
        """Instruction first, then the grids newest first, then the actions line."""
        head = [Segment("text", "task: "), instruction, Segment("text", "\n")]
        return head + blocks[::-1] + ([actions] if actions else [])

    def detect(self, text: str) -> bool:
        return text.startswith("task: ") and text.partition("\nt0 ")[2][:1].isdigit()


class LeanStyle(CompactStyle):
    """Fewest tokens per cell (not in the paper): like ``compact`` (instruction first, grids newest first)
    but one line per field of a grid, its cells space-separated in row-major order, rows split by
    `` / ``: ``t-1 semantic: wall wall door / floor ...`` then ``t-1 depth: 23 25 31 / ...``. With
    ``depth_format = "decimetres"`` a cell costs a word piece per field, so a 6x6 grid of both fields is
    about 90 BERT tokens (``compact``: about 120), and the same cell sits at the same place in every
    grid's line."""

    name = "lean"
    FIELDS = ("semantic", "depth", "color")

    def _fields(self, cfg: PromptConfig) -> list[str]:
        return [f for f in self.FIELDS if getattr(cfg, f)]

    def block_header(self, age: int, kind: str, n: int, cfg: PromptConfig) -> str:
        return f"t{age} {self._fields(cfg)[0]}: "

    def block_lines(self, n: int, cfg: PromptConfig) -> int:
        return len(self._fields(cfg))

    def block(self, age: int, kind: str, grid: Grid, cfg: PromptConfig) -> str:
        lines = []
        for f in self._fields(cfg):
            if f == "depth":
                rows = [[self.depth_text(float(d), cfg) for d in row] for row in grid.depth]
            else:
                rows = [[str(v).replace("_", " ") for v in row] for row in getattr(grid, f)]
            lines.append(f"t{age} {f}: " + " / ".join(" ".join(r) for r in rows) + "\n")
        return "".join(lines)

    def detect(self, text: str) -> bool:
        return text.startswith("task: ") and text.partition("\nt0 ")[2].startswith(self.FIELDS)


_STYLES: dict[str, PromptStyle] = {}


def register_style(style: PromptStyle) -> PromptStyle:
    """Add a style (``PromptConfig.style``, ``pipeline prompt --style`` and training then accept it)."""
    if not getattr(style, "name", ""):
        raise PipelineError("register_style: a style needs a name")
    _STYLES[style.name] = style
    return style


for _style in (PaperStyle(), SolnavCodeStyle(), CompactStyle(), LeanStyle()):
    register_style(_style)


def prompt_styles() -> tuple[str, ...]:
    """The registered style names, in registration order (the default first)."""
    return tuple(_STYLES)


def get_style(name: str) -> PromptStyle:
    try:
        return _STYLES[name]
    except KeyError:
        raise PipelineError(f"prompt style {name!r} is not one of {', '.join(prompt_styles())}") from None


def style_of(text: str) -> str | None:
    """The style a rendered prompt was written in (None: not a prompt of ours)."""
    return next((name for name, style in _STYLES.items() if style.detect(text)), None)


# --- what a prompt shows ----------------------------------------------------------------------------


@dataclass(frozen=True)
class PromptInputs:
    """What a prompt is rendered from: one frame per block of ``cfg.layout()`` (oldest first), the
    instruction, and the previous actions it shows (oldest first; None when ``prev_actions`` is 0)."""

    frames: tuple[Frame, ...]
    instruction: str
    actions: tuple[int, ...] | None = None


def prompt_inputs(
    frames: Sequence[Frame], instruction: str, cfg: PromptConfig, actions: Sequence[int] | None = None
) -> PromptInputs:
    """Frames padded / cut to the layout (fewer are padded by repeating the first, more cut to the last
    ``cfg.n_frames``), the instruction and the last ``cfg.prev_actions`` actions, validated."""
    if not isinstance(instruction, str):
        raise PipelineError(f"instruction: expected a str, got {type(instruction).__name__}")
    if isinstance(frames, Mapping) or not isinstance(frames, Sequence):
        raise PipelineError("frames: expected a list of frames (oldest first)")
    if len(frames) == 0:
        raise PipelineError("frames: empty list; a prompt needs at least the current frame")
    picked = _pad(frames, cfg.n_frames)
    shown = None
    if cfg.prev_actions:
        if actions is None:
            raise PipelineError(
                f"prompt: prev_actions={cfg.prev_actions} needs the agent's previous actions (actions=...)"
            )
        acts = list(actions)[-cfg.prev_actions :]
        shown = tuple(int(to_action(a, i)) for i, a in enumerate(acts))
    return PromptInputs(tuple(picked), instruction, shown)


def _pad(frames: Sequence[Frame], m: int) -> list[Frame]:
    """The last ``m`` frames, the first repeated in front when there are fewer (the episode start)."""
    picked = list(frames)[-m:]
    return [picked[0]] * (m - len(picked)) + picked


def _grid(frame: Frame, n: int, from_grid6: bool, index: int) -> Grid:
    if not isinstance(frame, Mapping):
        raise PipelineError(f"frame {index}: expected a dict resolution -> Grid, got {type(frame).__name__}")
    if from_grid6 and n != 6:
        if 6 not in frame:
            have = sorted(frame)
            raise PipelineError(f"frame {index}: history_from='grid6' needs a 6x6 grid; it has {have}")
        return downsample_grid(frame[6], n)
    if n not in frame:
        raise PipelineError(f"frame {index}: needs a {n}x{n} grid for this prompt; it has {sorted(frame)}")
    grid = frame[n]
    if not isinstance(grid, Grid):
        raise PipelineError(f"frame {index}: grid {n}: expected a Grid, got {type(grid).__name__}")
    return grid


def render_segments(inputs: PromptInputs, cfg: PromptConfig) -> list[Segment]:
    """The prompt of ``inputs`` as segments, in text order."""
    style = get_style(cfg.style)
    m = cfg.n_frames
    if len(inputs.frames) != m:
        raise PipelineError(f"prompt inputs: {len(inputs.frames)} frames for a layout of {m} blocks")
    grid6 = cfg.history_from == "grid6"
    blocks, grids = [], {}  # padding repeats frames: downsample each once
    for b, ((kind, n), frame) in enumerate(zip(cfg.layout(), inputs.frames, strict=True)):
        key = (id(frame), n)
        if key not in grids:
            grids[key] = _grid(frame, n, grid6, b)
        age = b - (m - 1)
        blocks.append(Segment("block", style.block(age, kind, grids[key], cfg), age))
    actions = None
    if cfg.prev_actions:
        names = [style.action_name(ACTION_NAMES[a]) for a in inputs.actions or ()]
        names = ["none"] * (cfg.prev_actions - len(names)) + names
        actions = Segment("actions", style.actions_line(", ".join(names)))
    return style.compose(blocks, actions, Segment("instruction", inputs.instruction))


def render_inputs(inputs: PromptInputs, cfg: PromptConfig) -> str:
    """The prompt text of ``inputs``."""
    return "".join(s.text for s in render_segments(inputs, cfg))


def render_prompt(
    frames: Sequence[Frame],
    instruction: str,
    cfg: PromptConfig | None = None,
    actions: Sequence[int] | None = None,
) -> str:
    """Render the prompt. ``frames`` oldest first, current last; fewer than ``cfg.n_frames`` are padded
    by repeating the first, more are cut to the last ``cfg.n_frames``. ``actions``: the actions taken
    before the current step, oldest first (used only when ``cfg.prev_actions`` > 0; see
    :func:`previous_actions`)."""
    cfg = cfg or PromptConfig()
    return render_inputs(prompt_inputs(frames, instruction, cfg, actions), cfg)


@dataclass(frozen=True)
class PromptTemplate:
    """A prompt rendered once with a hole for the instruction: the instructions that share a trajectory
    share everything else, so convert and augment render each step once and :meth:`fill` it."""

    before: str
    after: str

    def fill(self, instruction: str) -> str:
        return self.before + instruction + self.after


def prompt_template(
    frames: Sequence[Frame], cfg: PromptConfig, actions: Sequence[int] | None = None
) -> PromptTemplate:
    """The template of the prompt of ``frames`` (and ``actions``) for any instruction."""
    segments = render_segments(prompt_inputs(frames, "", cfg, actions), cfg)
    k = next(i for i, s in enumerate(segments) if s.kind == "instruction")
    return PromptTemplate("".join(s.text for s in segments[:k]), "".join(s.text for s in segments[k + 1 :]))


def history_spans(text: str, cfg: PromptConfig) -> list[tuple[int, int, int]]:
    """``(age, start, end)`` of every history block of a prompt rendered with ``cfg``, oldest first: the
    units truncation drops. Found by the style's own block headers at line starts, so it holds for every
    registered style; the instruction and the current block are never among them."""
    style = get_style(cfg.style)
    m = cfg.n_frames
    spans = []
    for b, (kind, n) in enumerate(cfg.layout()[:-1]):
        header = style.block_header(b - (m - 1), kind, n, cfg)
        start = 0 if text.startswith(header) else text.find("\n" + header) + 1
        if not text.startswith(header, start):
            continue  # not in this text (already dropped)
        end = start
        for _ in range(style.block_lines(n, cfg)):
            nl = text.find("\n", end)
            end = len(text) if nl < 0 else nl + 1
        spans.append((m - 1 - b, start, end))
    return spans


# --- the parts of a prompt (what the reading ablation replaces) -------------------------------------

PROMPT_PARTS = (
    "grids",
    "grids.long",
    "grids.short",
    "grids.current",
    "depth",
    "semantic",
    "color",
    "instruction",
    "prev_actions",
)
"""Every part a prompt may have. ``grids``: every block's grid; ``grids.<kind>``: the blocks of one frame
group; ``depth`` / ``semantic`` / ``color``: one field of every cell; the instruction; the previous
actions line."""

_GROUPS = {"grids.long": "Long", "grids.short": "Short", "grids.current": "Current"}


def prompt_parts(cfg: PromptConfig) -> list[str]:
    """The parts a prompt of ``cfg`` shows (a field that is off, an empty frame group or no actions line
    is not a part)."""
    kinds = {kind for kind, _ in cfg.layout()}
    present = {
        "grids": True,
        **{part: kind in kinds for part, kind in _GROUPS.items()},
        "depth": cfg.depth,
        "semantic": cfg.semantic,
        "color": cfg.color,
        "instruction": True,
        "prev_actions": cfg.prev_actions > 0,
    }
    return [p for p in PROMPT_PARTS if present[p]]


def blank_grid(n: int) -> Grid:
    """A grid that shows nothing: no valid depth, every label the mask token."""
    labels = np.full((n, n), MASK_TOKEN, dtype=object)
    return Grid(np.zeros((n, n), np.float32), labels, labels.copy())


def _shown(frames: Sequence[Frame], cfg: PromptConfig) -> list[Grid]:
    """The grid each block shows (the 6x6 one for every block with ``history_from = "grid6"``)."""
    grid6 = cfg.history_from == "grid6"
    return [_grid(f, 6 if grid6 else n, False, b) for b, ((_, n), f) in enumerate(zip(cfg.layout(), frames))]


def replace_part(
    inputs: PromptInputs, part: str, cfg: PromptConfig, donor: PromptInputs | None = None
) -> PromptInputs:
    """``inputs`` with ``part`` taken from ``donor`` (another sample's inputs, same config), or blanked
    when ``donor`` is None (grids: :func:`blank_grid`; instruction: empty; previous actions: ``none``)."""
    if part not in prompt_parts(cfg):
        raise PipelineError(
            f"prompt part {part!r} is not one of {', '.join(prompt_parts(cfg))} for this prompt"
        )
    if part == "instruction":
        return replace(inputs, instruction=donor.instruction if donor else "")
    if part == "prev_actions":
        return replace(inputs, actions=donor.actions if donor else ())
    mine = _shown(inputs.frames, cfg)
    theirs = _shown(donor.frames, cfg) if donor else [blank_grid(g.n) for g in mine]
    kinds = [kind for kind, _ in cfg.layout()]
    out = []
    for kind, a, b in zip(kinds, mine, theirs, strict=True):
        if part == "grids" or _GROUPS.get(part) == kind:
            g = b
        elif part in ("depth", "semantic", "color"):
            g = Grid(**{f: getattr(b if f == part else a, f) for f in ("depth", "semantic", "color")})
        else:
            g = a
        out.append({g.n: g})
    return replace(inputs, frames=tuple(out))


# --- steps ------------------------------------------------------------------------------------------


def frame_steps(t: int, cfg: PromptConfig) -> list[int]:
    """Episode steps of the frames a prompt at step ``t`` shows, oldest first, clamped at 0.

    Clamping repeats frame 0 for the history before the episode start (the reference behaviour).
    """
    if not isinstance(t, int) or isinstance(t, bool) or t < 0:
        raise PipelineError(f"frame_steps: step must be an integer >= 0, got {t!r}")
    m = cfg.n_frames
    return [max(0, t - (m - 1 - b)) for b in range(m)]


def shown_frames(frames: Sequence[Frame], cfg: PromptConfig) -> list[Frame]:
    """One frame per prompt block (padded / cut as :func:`render_prompt` does), each reduced to the grid
    that block shows (the 6x6 grid for every block with ``history_from = "grid6"``).

    Noise is drawn on these, not on every stored resolution: it is what the prompt shows, and it costs a
    third of noising whole frames.
    """
    return [{g.n: g} for g in _shown(_pad(frames, cfg.n_frames), cfg)]


def action_steps(t: int, cfg: PromptConfig) -> list[int]:
    """Episode steps whose actions a prompt at step ``t`` shows, oldest first: the last
    ``cfg.prev_actions`` before ``t`` (fewer at the episode start; none when ``prev_actions`` is 0)."""
    return list(range(max(0, t - cfg.prev_actions), t))


def previous_actions(actions: Sequence[int], t: int, cfg: PromptConfig) -> list[int]:
    """The actions a prompt at step ``t`` shows, from the episode's action sequence (``actions[i]`` taken
    at step ``i``)."""
    return [int(actions[s]) for s in action_steps(t, cfg)]


def prompt_from_json(path: str | Path, style: str | None = None) -> str:
    """Render ``{"instruction": str, "frames": [{"<n>": grid}, ...], "config"?: {...}, "actions"?: [...]}``
    from a file.

    Frames are oldest first and need only the grid of the resolution each is shown at; the optional
    ``config`` object sets :class:`PromptConfig` fields (``style``: the argument, else the file's, else
    ``paper``); ``actions`` are the SOL-Nav ids taken before the current step (for ``prev_actions``).
    Other top-level fields (``sample_id``) are ignored.
    """
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: file not found")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{p}: invalid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise PipelineError(f"{p}: expected an object with 'instruction' and 'frames'")
    for key in ("instruction", "frames"):
        if key not in doc:
            raise PipelineError(f"{p}: missing field {key!r}")
    if not isinstance(doc["frames"], list):
        raise PipelineError(f"{p}: field 'frames': expected a list (oldest first)")
    settings = doc.get("config", {})
    if not isinstance(settings, dict):
        raise PipelineError(f"{p}: field 'config': expected an object of prompt settings")
    try:
        chosen = style or settings.get("style") or "paper"
        cfg = prompt_config_from_dict({**settings, "style": chosen}, f"{p}: config")
        frames = [frame_from_json(f, f"{p}: frames[{i}]") for i, f in enumerate(doc["frames"])]
        actions = doc.get("actions")
        if actions is not None and not isinstance(actions, list):
            raise PipelineError("field 'actions': expected a list of SOL-Nav action ids (oldest first)")
        return render_prompt(frames, doc["instruction"], cfg, actions)
    except PipelineError as exc:
        msg = str(exc)
        raise PipelineError(msg if msg.startswith(str(p)) else f"{p}: {msg}") from None
