"""Job manifests: TOML with one table per stage, ``--set`` overrides, typed validation.

A stage declares its config as a (nested) dataclass; :func:`load_stage_config` reads the manifest's
table for that stage, applies ``--set section.key=value`` overrides, checks every key and type and names
the offending key on error (``convert.grids.resolutions: expected list[int], got 'six'``). Fields typed
``Path`` are resolved against the current working directory, so ``pipeline run convert manifests/demo.toml``
run from the repository root reads ``data/demo`` beside it. The resolved config is what gets stored with
every output, and its hash keys resumability.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from solnav.pipeline.compat import tomllib
from solnav.pipeline.errors import PipelineError

T = TypeVar("T")

STAGES = ("convert", "augment", "train", "eval", "dagger")


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file (a manifest, a label map, ...), naming the file when it is missing or invalid."""
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: {what} not found")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(f"{p}: invalid TOML: {exc}") from exc
    except RecursionError:  # tomllib recurses once per nested array / inline table
        raise PipelineError(f"{p}: invalid TOML: nested too deeply") from None


def load_manifest(path: str | Path) -> dict[str, Any]:
    """Parse a TOML job manifest, naming the file on a syntax error."""
    return read_toml(path, "manifest")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``convert.grids.resolutions=[6,4]`` -> (["convert","grids","resolutions"], [6, 4]).

    The value is parsed as a TOML value; anything that is not valid TOML is taken as a plain string, so
    ``--set convert.out=out/x`` works without quotes.
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise PipelineError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        raise PipelineError(f"--set {key.strip()}: value nested too deeply") from None
    return [k.strip() for k in key.split(".")], value


def apply_overrides(doc: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``doc`` with every ``--set`` applied (creating tables as needed)."""
    out = json.loads(json.dumps(doc, default=str))
    for text in overrides:
        keys, value = parse_override(text)
        node = out
        for k in keys[:-1]:
            nxt = node.setdefault(k, {})
            if not isinstance(nxt, dict):
                raise PipelineError(f"--set {text!r}: {k!r} is a value, not a table")
            node = nxt
        node[keys[-1]] = value
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; convert where TOML cannot express the type."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        if Path in args and isinstance(value, str) and not value.strip():
            return _coerce(value, Path, key)  # an optional path left empty is still not the current dir
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except PipelineError as exc:
                errors.append(str(exc))
        raise PipelineError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            choices = ", ".join(repr(a) for a in get_args(tp))
            raise PipelineError(f"{key}: expected one of {choices}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise PipelineError(f"{key}: expected {_type_name(tp)}, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise PipelineError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        elem = args[0] if args else Any
        items = [_coerce(v, elem, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise PipelineError(f"{key}: expected a table, got {value!r}")
        vt = get_args(tp)[1] if get_args(tp) else Any
        return {str(k): _coerce(v, vt, f"{key}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise PipelineError(f"{key}: expected a table, got {value!r}")
        return from_dict(tp, value, key)
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise PipelineError(f"{key}: expected a path, got {value!r}")
        if not str(value).strip():  # Path("") is the current directory: never what was meant
            raise PipelineError(f"{key}: expected a path, got an empty string")
        return Path(value).expanduser().absolute()
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PipelineError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise PipelineError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise PipelineError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise PipelineError(f"{key}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise PipelineError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str) -> T:
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys and wrong types by name."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise PipelineError(f"{prefix}.{unknown[0]}: unknown key (known keys: {known})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}"
        if name in data:
            kwargs[name] = _coerce(data[name], hints[name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise PipelineError(f"{key}: required key is missing")
    try:
        obj = cls(**kwargs)
    except PipelineError as exc:
        raise PipelineError(f"{prefix}: {exc}") from exc
    return obj


def to_dict(obj: Any) -> Any:
    """A JSON-able view of a config (paths as strings, tuples as lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_hash(obj: Any) -> str:
    """sha256 of the canonical JSON of a config: equal configs, equal hashes."""
    text = json.dumps(to_dict(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def load_stage_config(
    manifest: str | Path | dict[str, Any], stage: str, cls: type[T], overrides: list[str] | None = None
) -> T:
    """Read ``[stage]`` from a manifest (path or parsed dict), apply overrides, validate into ``cls``."""
    doc = manifest if isinstance(manifest, dict) else load_manifest(manifest)
    where = manifest if not isinstance(manifest, dict) else "manifest"
    unknown = sorted(k for k in doc if k not in STAGES)
    if unknown:  # a misspelled table would otherwise be ignored, and its stage run with defaults
        raise PipelineError(f"{where}: unknown table [{unknown[0]}] (known: {', '.join(STAGES)})")
    for text in overrides or []:
        head = text.split("=", 1)[0].split(".", 1)[0].strip()
        if head != stage and head not in doc:
            raise PipelineError(f"--set {text!r}: unknown section {head!r}")
    doc = apply_overrides(doc, overrides or [])
    if stage not in doc:
        raise PipelineError(f"{where}: no [{stage}] table")
    if not isinstance(doc[stage], dict):
        raise PipelineError(f"{where}: {stage}: expected a [{stage}] table, got {doc[stage]!r}")
    return from_dict(cls, doc[stage], stage)
