"""The layers hold: imports only point down (commands -> stages -> core), stages do not import each
other, and no module-level import cycle exists. Read from the source (ast), so it costs no imports."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "stages", "train", "eval", "solnav")
"""Top-level folders of the ``solnav`` import name (``solnav/`` holds the commands and the public API)."""

ALLOWED_SIDEWAYS: set[tuple[str, str]] = set()
"""Known sideways edges between stages (none: the policy API both train and eval use is in the core,
``pipeline/policy/``)."""


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "solnav":
        parts = parts[1:]
    if parts and parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["solnav", *parts])


def _layer(module: str) -> tuple[int, str]:
    """(rank, unit): 0 core, 1 a stage (its package), 2 a command; higher ranks may import lower."""
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else ""
    if top == "pipeline":
        return 0, "pipeline"
    if top == "stages":
        return 1, "stages"
    if top in ("train", "eval"):
        return 1, top
    return 2, "commands"


def _imports(path: Path, module: str) -> list[tuple[str, bool]]:
    """(imported module, at module level) for every ``solnav`` import of a file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level = {id(n) for n in tree.body}
    found: list[tuple[str, bool]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = module.split(".")[: -node.level + (1 if path.name == "__init__.py" else 0) or None]
            name = ".".join(base + ([node.module] if node.module else []))
        elif isinstance(node, ast.ImportFrom):
            name = node.module or ""
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("solnav"):
                    found.append((a.name, id(node) in top_level))
            continue
        else:
            continue
        if name.startswith("solnav"):
            guarded = isinstance(node, ast.ImportFrom) and id(node) not in top_level
            found.append((name, not guarded))
    return found


def _graph() -> dict[str, list[tuple[str, bool]]]:
    graph = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if (
                "data" in path.relative_to(ROOT).parts
                or path.name.startswith("_")
                and path.name != "__init__.py"
            ):
                continue
            module = _module(path)
            graph[module] = _imports(path, module)
    return graph


def test_imports_only_point_down() -> None:
    wrong = []
    for module, imports in _graph().items():
        if module == "solnav":  # the public API re-exports from every layer
            continue
        rank, unit = _layer(module)
        for target, _ in imports:
            t_rank, t_unit = _layer(target)
            if t_rank > rank or (
                t_rank == rank == 1 and t_unit != unit and (unit, t_unit) not in ALLOWED_SIDEWAYS
            ):
                wrong.append(f"{module} -> {target}")
    assert not wrong, "imports that point up or sideways:\n" + "\n".join(sorted(wrong))


def test_no_module_level_import_cycle() -> None:
    graph = _graph()
    edges = {m: sorted({t for t, top in imps if top and t in graph and t != m}) for m, imps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in edges[m]:
            if state.get(t) == 1:
                return stack[stack.index(t) :] + [t]
            if t not in state and (cycle := visit(t)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (cycle := visit(m)):
            raise AssertionError("module-level import cycle: " + " -> ".join(cycle))
