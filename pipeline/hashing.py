"""Content hashes of input files, cached by (path, size, mtime) so that reruns stay cheap.

Every stage binds its output to the content of every file it reads (episodes, gt, scene files, colour
table, input shards, checkpoints). Hashing tens of gigabytes of MP3D scenes on every rerun would cost
minutes, so a digest is kept in a small SQLite table (``$SOLNAV_CACHE`` or ``~/.cache/solnav-pipeline``)
keyed by the file's absolute path, size and modification time; a file that changed in any of those is
hashed again. SQLite because several worker processes may ask at once.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from collections.abc import Iterable
from pathlib import Path

_DB: sqlite3.Connection | None = None


def cache_root() -> Path:
    return Path(os.environ.get("SOLNAV_CACHE") or Path.home() / ".cache" / "solnav-pipeline")


def _db() -> sqlite3.Connection | None:
    global _DB
    if _DB is None:
        try:
            root = cache_root()
            root.mkdir(parents=True, exist_ok=True)
            _DB = sqlite3.connect(root / "file-hashes.sqlite", timeout=30)
            _DB.execute(
                "CREATE TABLE IF NOT EXISTS hashes (path TEXT PRIMARY KEY, size INTEGER, mtime_ns INTEGER,"
                " sha256 TEXT)"
            )
        except (OSError, sqlite3.Error):  # no writable cache: hash every time, still correct
            return None
    return _DB


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's content (from the cache when its path, size and mtime are unchanged)."""
    p = Path(path).absolute()
    st = p.stat()
    db = _db()
    if db is not None:
        try:
            row = db.execute("SELECT size, mtime_ns, sha256 FROM hashes WHERE path = ?", (str(p),)).fetchone()
            if row and row[0] == st.st_size and row[1] == st.st_mtime_ns:
                return row[2]
        except sqlite3.Error:
            db = None
    digest = _sha256(p)
    if db is not None:
        try:
            with db:
                db.execute(
                    "INSERT OR REPLACE INTO hashes VALUES (?, ?, ?, ?)",
                    (str(p), st.st_size, st.st_mtime_ns, digest),
                )
        except sqlite3.Error:
            pass
    return digest


def fingerprints(paths: Iterable[Path]) -> dict[str, str]:
    """``{absolute path: sha256}`` of files, sorted by path (what an output records as its inputs)."""
    return {str(Path(p).absolute()): file_sha256(p) for p in sorted(set(map(Path, paths)))}


def digest_of(prints: dict[str, str]) -> str:
    """One sha256 over a set of file fingerprints (order-independent)."""
    text = "".join(f"{k}\0{v}\n" for k, v in sorted(prints.items()))
    return hashlib.sha256(text.encode()).hexdigest()


def first_change(before: dict[str, str], now: dict[str, str]) -> str:
    """A sentence naming the first input that differs between two fingerprint sets."""
    for path in sorted(set(before) | set(now)):
        a, b = before.get(path), now.get(path)
        if a != b:
            if a is None:
                return f"input {path} was not read when this output was written"
            if b is None:
                return f"input {path} is no longer read"
            return f"input {path} changed since this output was written (sha256 {a[:12]} -> {b[:12]})"
    return "the inputs differ"


def local_files(source: str | Path | None) -> list[Path]:
    """The files of a local model directory (every byte a stage loads from it), sorted; none for a hub
    id or an empty setting. Hidden files and caches are left out."""
    if not source or not Path(source).is_dir():
        return []
    root = Path(source)
    return sorted(
        p
        for p in root.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
