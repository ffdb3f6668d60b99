"""kill -9 trials for convert: is a killed-and-rerun conversion byte-identical to a clean one?

    python scripts/fault_trials.py [--trials 10] [--seed 0] [--work DIR]

Converts a small demo (3 houses x 4 paths, 6 shards) once cleanly; then, per trial, starts the same
conversion into a fresh directory (alternating -j 1 and -j 2), sends SIGKILL to the driver alone at a
random point (after a random number of finished shards plus a random delay), checks that no worker
survives it by more than 10 s, reruns to completion and compares every shard's bytes with the clean run.
Prints one JSON line: trials, kills that landed before the end, identical outputs, surviving workers.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]


def _cmd(demo: Path, out: Path, jobs: int) -> list[str]:
    sets = [
        f'convert.episodes="{demo / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'convert.scenes="{demo / "scene_datasets"}"',
        f'convert.out="{out}"',
        "convert.shards=6",
    ]
    cmd = [sys.executable, "-m", "solnav.cli", "run", "convert", str(REPO / "manifests" / "demo.toml")]
    return cmd + ["--json", "-j", str(jobs)] + [x for s in sets for x in ("--set", s)]


def _shards(out: Path) -> dict[str, bytes]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {s["path"]: (out / s["path"]).read_bytes() for s in manifest["shards"]}


def _trial(demo: Path, out: Path, jobs: int, rng: random.Random, shards: int) -> tuple[bool, int]:
    """Kill one run; returns (the kill landed before the end, processes that outlived it by 10 s)."""
    proc = subprocess.Popen(_cmd(demo, out, jobs), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after, delay = rng.randint(0, shards - 1), rng.uniform(0.0, 1.5)
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if len(list((out / "_state").glob("*.json"))) >= after:
            time.sleep(delay)
            break
        time.sleep(0.02)
    if proc.poll() is not None:
        return False, 0
    family = psutil.Process(proc.pid).children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)  # the driver only: its workers must follow by themselves
    proc.wait()
    _, alive = psutil.wait_procs(family, timeout=10)
    for p in alive:
        p.kill()
    return not (out / "manifest.json").exists(), len(alive)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="solnav-faults-"))
    from solnav.pipeline.demo.generate import generate

    demo = work / "demo"
    generate(demo, scenes=3, episodes_per_scene=4, seed=args.seed, fmt="r2r", progress=False)
    clean = work / "clean"
    subprocess.run(_cmd(demo, clean, 1), check=True, capture_output=True)
    reference = _shards(clean)
    rng = random.Random(args.seed)
    landed = identical = survivors = 0
    for i in range(args.trials):
        out = work / f"trial-{i}"
        hit, alive = _trial(demo, out, 1 + i % 2, rng, len(reference) // 2)
        landed += hit
        survivors += alive
        subprocess.run(_cmd(demo, out, 1), check=True, capture_output=True)
        identical += _shards(out) == reference
    result = {"trials": args.trials, "kills_before_the_end": landed, "identical": identical}
    print(json.dumps({**result, "processes_outliving_the_driver": survivors, "work": str(work)}))
    return 0 if identical == args.trials and not survivors else 1


if __name__ == "__main__":
    raise SystemExit(main())
