"""The demo's episode files in the R2R-CE and RxR-CE formats (``docs/formats.md``): one episodes file and
one gt file per split (and per role for RxR), gzip-compressed JSON written deterministically."""

from __future__ import annotations

import gzip
import json
import re
from pathlib import Path
from typing import Any

SPLITS = ("train", "val_seen", "val_unseen")
R2R_DIR = "R2R_VLNCE_synthetic"
RXR_DIR = "RxR_VLNCE_synthetic"
SUCCESS_RADIUS = 3.0
MAX_TOKENS = 200


def write_json_gz(path: Path, obj: Any) -> None:
    """Deterministic gzip (no timestamp, no file name in the header)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.dumps(obj, separators=(",", ":")).encode()
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        gz.write(data)
    tmp.replace(path)


def _tokenize(text: str) -> list[str]:
    return re.findall(r"[\w']+|[.,!?;]", text.lower())


def _episode_record(
    e: dict[str, Any], episode_id: Any, trajectory_id: Any, instruction: dict[str, Any]
) -> dict:
    """The fields R2R-CE and RxR-CE episodes share (ids are ints in R2R, strings in RxR)."""
    t = e["traj"]
    return {
        "episode_id": episode_id,
        "trajectory_id": trajectory_id,
        "scene_id": e["scene_id"],
        "start_position": t["start_position"],
        "start_rotation": t["start_rotation"],
        "info": {"geodesic_distance": t["geodesic_distance"]},
        "goals": [{"position": t["goal"], "radius": SUCCESS_RADIUS}],
        "instruction": instruction,
        "reference_path": t["reference_path"],
    }


def _gt_record(t: dict[str, Any]) -> dict[str, Any]:
    return {"actions": t["actions"], "forward_steps": t["forward_steps"], "locations": t["locations"]}


def r2r_files(root: Path, split_eps: dict[str, list[dict[str, Any]]]) -> None:
    words = sorted({w for eps in split_eps.values() for e in eps for w in _tokenize(e["text"])})
    itos = ["<PAD>", "<UNK>", *words]
    stoi = {w: i for i, w in enumerate(itos)}
    vocab = {
        "word_list": itos,
        "word2idx_dict": stoi,
        "itos": itos,
        "stoi": stoi,
        "num_vocab": len(itos),
        "UNK_INDEX": 1,
        "PAD_INDEX": 0,
    }
    for split in SPLITS:
        episodes, gt = [], {}
        for e in split_eps[split]:
            t = e["traj"]
            tokens = [stoi.get(w, 1) for w in _tokenize(e["text"])][:MAX_TOKENS]
            instruction = {
                "instruction_text": e["text"],
                "instruction_tokens": tokens + [0] * (MAX_TOKENS - len(tokens)),
            }
            episodes.append(_episode_record(e, e["episode_id"], e["trajectory_id"], instruction))
            gt[str(e["episode_id"])] = _gt_record(t)
        d = root / split
        write_json_gz(d / f"{split}.json.gz", {"episodes": episodes, "instruction_vocab": vocab})
        write_json_gz(d / f"{split}_gt.json.gz", gt)


def rxr_files(root: Path, split_eps: dict[str, list[dict[str, Any]]]) -> None:
    for split in SPLITS:
        for role in ("guide", "follower"):
            episodes, gt = [], {}
            for e in split_eps[split]:
                if e["role"] != role:
                    continue
                t = e["traj"]
                words = e["text"].split()
                timed = [
                    {"word": w, "start_time": round(0.4 * i, 2), "end_time": round(0.4 * i + 0.35, 2)}
                    for i, w in enumerate(words)
                ]
                instruction = {
                    "instruction_id": str(e["instruction_id"]),
                    "instruction_text": e["text"],
                    "language": e["language"],
                    "annotator_id": str(e["annotator_id"]),
                    "edit_distance": e["edit_distance"],
                    "timed_instruction": timed,
                }
                episodes.append(
                    _episode_record(e, str(e["episode_id"]), str(e["trajectory_id"]), instruction)
                )
                gt[str(e["episode_id"])] = _gt_record(t)
            d = root / split
            write_json_gz(d / f"{split}_{role}.json.gz", {"episodes": episodes})
            write_json_gz(d / f"{split}_{role}_gt.json.gz", gt)
