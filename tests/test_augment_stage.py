"""The augment stage on shards written by "another tool" (plain pyarrow here) and on the demo conversion.

The small corpus below is written without the pipeline's writer (plain string lists, variable-size
lists, no manifest.json) so the stage is exercised as a consumer of the documented schema only.
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from solnav.pipeline.config import load_stage_config
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.colors import DEFAULT_COLOR_TABLE
from solnav.pipeline.obs.grids import Grid
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig, frame_steps, render_prompt
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.shards import sha256_file
from solnav.stages.augment import AugmentConfig, run

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "manifests" / "demo.toml"
STEPS = 6
INSTRUCTIONS = {
    "e1": "Walk past the wall and the chair, turn left at the door and stop by the table.",
    "e2": "Go up the stairs, turn right at the window and wait next to the plant.",
}
NOISE = NoiseConfig(
    mask_semantic=0.1, replace_semantic=0.05, mask_color=0.2, replace_color=0.1, depth_jitter=0.05
)


def _grid(rng: np.random.Generator, n: int) -> Grid:
    depth = rng.uniform(0.5, 6.0, (n, n)).astype(np.float32)
    depth[0, 0] = 0.0  # a cell without a valid pixel: never jittered
    sem = rng.choice(np.array(MPCAT40[1:20], dtype=object), (n, n))
    col = rng.choice(np.array(DEFAULT_COLOR_TABLE.names, dtype=object), (n, n))
    return Grid(depth, sem, col)


def write_tool_corpus(
    root: Path, seed: int = 0, drop: str | None = None, frames_drop: str | None = None, shards: int = 1
) -> Path:
    """One trajectory of STEPS frames and two instructions on it, written with plain pyarrow types
    (``shards=2``: one samples shard per instruction, both pointing into the one frames shard)."""
    rng = np.random.default_rng(seed)
    frames = [{n: _grid(rng, n) for n in (6, 4, 2)} for _ in range(STEPS)]
    cfg = PromptConfig()
    fcols: dict[str, list] = {"frames_key": [], "dataset": [], "split": [], "scene": [], "step": []}
    fcols.update(position=[], yaw=[], action=[])
    for t, f in enumerate(frames):
        for k, v in (("frames_key", "train/t0"), ("dataset", "r2r"), ("split", "train"), ("scene", "s0")):
            fcols[k].append(v)
        fcols["step"].append(t)
        fcols["position"].append([float(t), 0.0, 0.0])
        fcols["yaw"].append(0.0)
        fcols["action"].append(3 if t < STEPS - 1 else 0)
        for n, g in f.items():
            fcols.setdefault(f"depth_{n}", []).append(g.depth.ravel().tolist())
            fcols.setdefault(f"semantic_{n}", []).append(list(g.semantic.ravel()))
            fcols.setdefault(f"color_{n}", []).append(list(g.color.ravel()))
    if frames_drop:
        del fcols[frames_drop]
    scols: dict[str, list] = {}
    for eid, text in INSTRUCTIONS.items():
        for t in range(STEPS):
            fs = frame_steps(t, cfg)
            acts = [3 if s < STEPS - 1 else 0 for s in range(t, t + 4)]
            row = {
                "sample_id": f"train/{eid}/{t}",
                "dataset": "r2r",
                "split": "train",
                "scene": "s0",
                "episode_id": eid,
                "trajectory_id": "t0",
                "instruction_id": eid,
                "language": "en-US",
                "instruction": text,
                "step": t,
                "episode_length": STEPS,
                "actions": acts,
                "frames_key": "train/t0",
                "frame_steps": fs,
                "prompt": render_prompt([frames[s] for s in fs], text, cfg),
                "prompt_style": "paper",
            }
            for k, v in row.items():
                scols.setdefault(k, []).append(v)
    if drop:
        del scols[drop]
    (root / "frames").mkdir(parents=True)
    (root / "samples").mkdir()
    pq.write_table(pa.table(fcols), root / "frames" / "train-00000-of-00001.parquet")
    table = pa.table(scols)
    for i in range(shards):
        part = table.slice(i * len(table) // shards, len(table) // shards)
        pq.write_table(part, root / "samples" / f"train-{i:05d}-of-{shards:05d}.parquet")
    return root


def _cfg(inp: Path, out: Path, **kw: object) -> AugmentConfig:
    base: dict = dict(input=inp, out=out, noise_copies=2, noise=NOISE)
    base.update(kw)
    return AugmentConfig(**base)


def _rows(out: Path) -> list[dict]:
    return pq.read_table(out / "samples" / "train-00000-of-00001.parquet").to_pylist()


@pytest.fixture()
def corpus(tmp_path: Path) -> Path:
    return write_tool_corpus(tmp_path / "in")


def test_noise_copies_link_to_their_source(corpus: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    summary = run(_cfg(corpus, out), progress=False)
    rows = _rows(out)
    n = 2 * STEPS
    assert summary["originals"] == n and summary["noisy"] == 2 * n and summary["total"] == len(rows) == 3 * n
    by_id = {r["sample_id"]: r for r in rows}
    for r in rows:
        src = by_id[r["source_sample_id"]]
        assert src["noise"] == "{}" and src["noise_seed"] == -1 and src["instruction_source"] == "original"
        for k in ("actions", "frame_steps", "frames_key", "step", "instruction", "episode_id"):
            assert r[k] == src[k]
        if r["noise"] != "{}":
            assert r["sample_id"] in (f"{src['sample_id']}#n1", f"{src['sample_id']}#n2")
            assert NoiseConfig(**json.loads(r["noise"])) == NOISE
            assert r["prompt"] != src["prompt"]
    # Frames pass through unchanged; the manifest documents the counts and the formula.
    assert sha256_file(out / "frames/train-00000-of-00001.parquet") == sha256_file(
        corpus / "frames/train-00000-of-00001.parquet"
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["rows"]["train"] == {"originals": n, "paraphrased": 0, "noisy": 2 * n, "total": 3 * n}
    assert "noise_copies" in manifest["row_formula"]


def test_a_noisy_prompt_is_reproducible_from_its_row(corpus: Path, tmp_path: Path) -> None:
    """The corpus reader re-creates every stored noisy prompt from frames + ``noise`` + ``noise_seed``."""
    from solnav.pipeline.corpus import Corpus

    out = tmp_path / "out"
    run(_cfg(corpus, out), progress=False)
    reader = Corpus.open(out)
    noisy = [r for r in _rows(out) if r["noise"] != "{}"]
    assert noisy
    for r in noisy:
        assert reader.render(r, PromptConfig()) == r["prompt"]
        assert reader.prompt(r, PromptConfig(), render=True) == r["prompt"]


def test_same_seed_same_bytes_other_seed_other_noise(corpus: Path, tmp_path: Path) -> None:
    run(_cfg(corpus, tmp_path / "a"), progress=False)
    run(_cfg(corpus, tmp_path / "b"), progress=False)
    run(_cfg(corpus, tmp_path / "c", seed=1), progress=False)
    rel = "samples/train-00000-of-00001.parquet"
    assert sha256_file(tmp_path / "a" / rel) == sha256_file(tmp_path / "b" / rel)
    a, c = _rows(tmp_path / "a"), _rows(tmp_path / "c")
    assert [r["sample_id"] for r in a] == [r["sample_id"] for r in c]
    clean = [(x["prompt"], y["prompt"]) for x, y in zip(a, c, strict=True) if x["noise"] == "{}"]
    noisy = [(x["prompt"], y["prompt"]) for x, y in zip(a, c, strict=True) if x["noise"] != "{}"]
    assert all(p == q for p, q in clean) and all(p != q for p, q in noisy)


_CELL = re.compile(r"\[(\d+),(\d+)\]: depth=([0-9.]+), semantic=([^,]+), color=([^;\n]+)")
_VALUES = re.compile(r"(depth=)[^,]+|(semantic=)[^,]+|(color=)[^;\n]+")


def test_measured_rates_match_the_configured_rates(corpus: Path, tmp_path: Path) -> None:
    """Over ~26k shown cells per field the masking / replacement rates lie within 4 sigma of the config;
    depth jitter has the configured standard deviation and never touches an invalid (0) cell."""
    out = tmp_path / "out"
    run(_cfg(corpus, out, noise_copies=20), progress=False)
    rows = _rows(out)
    clean = {r["sample_id"]: r["prompt"] for r in rows if r["noise"] == "{}"}
    counts = {"semantic": [0, 0, 0], "color": [0, 0, 0]}  # masked, replaced, cells
    diffs, zero_cells = [], 0
    for r in rows:
        if r["noise"] == "{}":
            continue
        before = _CELL.findall(clean[r["source_sample_id"]])
        after = _CELL.findall(r["prompt"])
        assert len(before) == len(after) == 16 * 4 + 2 * 16 + 36
        for b, a in zip(before, after, strict=True):
            assert a[:2] == b[:2]
            for field, k in (("semantic", 3), ("color", 4)):
                c = counts[field]
                c[0] += a[k] == "[MASK]"
                c[1] += a[k] not in ("[MASK]", b[k])
                c[2] += 1
            if float(b[2]) == 0.0:
                zero_cells += 1
                assert float(a[2]) == 0.0
            else:
                diffs.append(float(a[2]) - float(b[2]))
    for field, mask, repl in (("semantic", 0.1, 0.05), ("color", 0.2, 0.1)):
        masked, replaced, n = counts[field]
        for got, want in ((masked / n, mask), (replaced / n, repl)):
            assert abs(got - want) < 4 * np.sqrt(want * (1 - want) / n), (field, got, want, n)
    assert zero_cells > 0
    assert abs(np.std(diffs) - 0.05) < 0.005 and abs(np.mean(diffs)) < 0.003


def test_noise_never_touches_instruction_headers_or_coordinates(tmp_path: Path) -> None:
    """Instructions that name labels ("wall", "chair", "door") survive heavy noise verbatim; every line
    but the cell values is identical to the clean prompt."""
    corpus = write_tool_corpus(tmp_path / "in", seed=3)
    heavy = NoiseConfig(
        mask_semantic=0.5, replace_semantic=0.5, mask_color=0.5, replace_color=0.5, depth_jitter=1.0
    )
    out = tmp_path / "out"
    run(_cfg(corpus, out, noise=heavy, noise_copies=3), progress=False)
    rows = _rows(out)
    clean = {r["sample_id"]: r["prompt"] for r in rows if r["noise"] == "{}"}
    checked = 0
    for r in rows:
        if r["noise"] == "{}":
            continue
        before, after = clean[r["source_sample_id"]], r["prompt"]
        assert before != after
        assert _VALUES.sub(r"\1\2\3", after) == _VALUES.sub(r"\1\2\3", before)
        assert after.endswith("### Task Instruction: \n" + r["instruction"] + "\n")
        assert r["instruction"] in INSTRUCTIONS.values()
        checked += 1
    assert checked == 3 * 2 * STEPS


class _Server:
    def __enter__(self) -> str:
        from test_augment_paraphrase import Server

        self.s = Server()
        self.s.thread.start()
        return self.s.url

    def __exit__(self, *exc: object) -> None:
        self.s.httpd.shutdown()
        self.s.httpd.server_close()


@pytest.fixture()
def llm_url() -> Iterator[str]:
    with _Server() as url:
        yield url


def _para(url: str, cache: Path, **kw: object) -> dict:
    base = dict(backend="openai", model="fake-llm", base_url=url, variants=2, cache=str(cache), retries=0)
    base.update(kw)
    return base


def test_paraphrased_rows_rerender_the_prompt(corpus: Path, tmp_path: Path, llm_url: str) -> None:
    from test_augment_paraphrase import paraphrase_of

    from solnav.stages.paraphrase import ParaphraseConfig

    out = tmp_path / "out"
    pcfg = ParaphraseConfig(**_para(llm_url, tmp_path / "cache.sqlite"))  # type: ignore[arg-type]
    summary = run(_cfg(corpus, out, paraphrase=pcfg, noise_copies=1), progress=False)
    n = 2 * STEPS
    assert summary["paraphrase"]["instructions"] == 2 and summary["paraphrase"]["calls"] == 4
    assert (summary["originals"], summary["paraphrased"], summary["noisy"]) == (n, 2 * n, 3 * n)
    rows = _rows(out)
    by_id = {r["sample_id"]: r for r in rows}
    variants = [r for r in rows if r["instruction_source"] == "fake-llm" and r["noise"] == "{}"]
    assert len(variants) == 2 * n
    for r in variants:
        src = by_id[r["source_sample_id"]]
        k = int(r["sample_id"].rsplit("#p", 1)[1])
        assert r["instruction"] == paraphrase_of(src["instruction"], k - 1)
        assert r["prompt"] == src["prompt"].replace(src["instruction"], r["instruction"])
        assert r["actions"] == src["actions"] and r["instruction_id"] == f"{src['instruction_id']}#p{k}"
        assert by_id[f"{r['sample_id']}n1"]["instruction"] == r["instruction"]
    # A rerun of the finished output makes no call and says so (not the first run's counts).
    done = run(_cfg(corpus, out, paraphrase=pcfg, noise_copies=1), progress=False)
    assert done["status"] == "up to date" and done["paraphrase"]["calls"] == 0
    # A rerun into a fresh dir with the same cache calls the model zero times.
    again = run(_cfg(corpus, tmp_path / "out2", paraphrase=pcfg, noise_copies=1), progress=False)
    assert again["paraphrase"]["calls"] == 0 and again["paraphrase"]["cache_hits"] == 4
    assert sha256_file(out / "samples/train-00000-of-00001.parquet") == sha256_file(
        tmp_path / "out2/samples/train-00000-of-00001.parquet"
    )


def test_unreachable_endpoint_keeps_every_original(corpus: Path, tmp_path: Path) -> None:
    from solnav.stages.paraphrase import ParaphraseConfig

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    pcfg = ParaphraseConfig(**_para(f"http://127.0.0.1:{port}/v1", tmp_path / "c.sqlite"))  # type: ignore[arg-type]
    out = tmp_path / "out"
    summary = run(_cfg(corpus, out, paraphrase=pcfg, noise_copies=1), progress=False)
    n = 2 * STEPS
    assert (summary["originals"], summary["paraphrased"], summary["noisy"]) == (n, 0, n)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["paraphrase"]["instructions_failed"] == 2
    assert manifest["paraphrase"]["errors"] == {"endpoint unreachable": 4}
    assert {r["instruction_source"] for r in _rows(out)} == {"original"}
    # the environment's fault is not cached as done: a rerun asks again instead of "up to date"
    again = run(_cfg(corpus, out, paraphrase=pcfg, noise_copies=1), progress=False)
    assert again["status"] != "up to date" and again["paraphrase"]["errors"] == {"endpoint unreachable": 4}


@pytest.mark.parametrize(
    ("drop", "frames_drop", "message"),
    [
        ("frame_steps", None, "missing column(s) frame_steps"),
        ("instruction", None, "missing column(s) instruction"),
        (None, "semantic_4", "missing column(s) semantic_4"),
    ],
)
def test_missing_columns_are_named(
    tmp_path: Path, drop: str | None, frames_drop: str | None, message: str
) -> None:
    corpus = write_tool_corpus(tmp_path / "in", drop=drop, frames_drop=frames_drop)
    with pytest.raises(PipelineError, match=re.escape(message)):
        run(_cfg(corpus, tmp_path / "out"), progress=False)
    assert not (tmp_path / "out" / "samples").exists()


def test_missing_frames_are_named(corpus: Path, tmp_path: Path) -> None:
    (corpus / "frames" / "train-00000-of-00001.parquet").unlink()
    with pytest.raises(PipelineError, match=r"frames: augment.input: no frames shards for \['train'\]"):
        run(_cfg(corpus, tmp_path / "out"), progress=False)
    summary = run(_cfg(corpus, tmp_path / "out", write_prompt=False), progress=False)
    rows = _rows(tmp_path / "out")
    assert summary["noisy"] == 2 * summary["originals"]
    assert all(r["prompt"] is None for r in rows if r["noise"] != "{}")


def test_output_over_the_input_is_refused(corpus: Path) -> None:
    with pytest.raises(PipelineError, match="augment.out: must differ"):
        run(_cfg(corpus, corpus), progress=False)


def test_mistyped_column_is_named(corpus: Path, tmp_path: Path) -> None:
    path = corpus / "samples" / "train-00000-of-00001.parquet"
    t = pq.read_table(path)
    t = t.set_column(
        t.schema.get_field_index("step"), "step", pa.array([str(v) for v in t["step"].to_pylist()])
    )
    pq.write_table(t, path)
    with pytest.raises(PipelineError, match=r"train-00000-of-00001.parquet: column 'step' has type string"):
        run(_cfg(corpus, tmp_path / "out"), progress=False)


def test_a_prompt_config_that_does_not_match_the_input_is_refused(corpus: Path, tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match="augment.prompt"):
        run(_cfg(corpus, tmp_path / "out", prompt=PromptConfig(style="solnav_code")), progress=False)


def test_rerun_redoes_only_what_is_missing(corpus: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = run(_cfg(corpus, out), progress=False)
    shard = out / "samples/train-00000-of-00001.parquet"
    digest = sha256_file(shard)
    assert run(_cfg(corpus, out), progress=False)["status"] == "up to date"
    shard.unlink()
    again = run(_cfg(corpus, out), progress=False)
    assert again["shards_written"] == 1 and again["shards_reused"] == 1
    assert sha256_file(shard) == digest and again["total"] == first["total"]
    with pytest.raises(PipelineError, match="config hash"):
        run(_cfg(corpus, out, noise_copies=3), progress=False)


def test_cli_noise_copies_flag(corpus: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from solnav.cli import app

    out = tmp_path / "out"
    args = ["run", "augment", str(DEMO), "--set", f"augment.input={corpus}", "--set", f"augment.out={out}"]
    res = CliRunner().invoke(app, [*args, "--noise-copies", "3", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["noisy"] == 3 * summary["originals"] == 3 * 2 * STEPS
    bad = CliRunner().invoke(
        app, [*args[:-2], "--set", f"augment.out={tmp_path / 'o2'}", "--set", "augment.x=1"]
    )
    assert bad.exit_code == 2 and "augment.x" in bad.output


def test_noise_copies_without_noise_rates_are_refused(corpus: Path, tmp_path: Path) -> None:
    with pytest.raises(
        PipelineError, match=r"augment.noise_copies: 2 copies, but \[augment.noise\] sets no rate"
    ):
        _cfg(corpus, tmp_path / "out", noise=NoiseConfig())
    summary = run(_cfg(corpus, tmp_path / "out", noise=NoiseConfig(), noise_copies=0), progress=False)
    assert summary["total"] == summary["originals"] == 2 * STEPS


def test_demo_manifest_table_works_offline() -> None:
    cfg = load_stage_config(DEMO, "augment", AugmentConfig)
    assert cfg.paraphrase.backend == "none" and cfg.noise_copies >= 1 and cfg.noise.active
    assert cfg.out.parts[-3:] == ("out", "demo", "augment")


@pytest.mark.slow
def test_demo_conversion_augmented_and_read_with_datasets(
    demo_convert: Path, tmp_path: Path, llm_url: str
) -> None:
    """Augment the demo conversion (val_seen: paraphrases + 2 noise copies; other splits copied) and read
    it back with ``datasets``: row counts are originals + K variants + noise copies, as in the manifest."""
    datasets = pytest.importorskip("datasets")
    from solnav.stages.paraphrase import ParaphraseConfig

    out = tmp_path / "aug"
    overrides = [f"augment.input={demo_convert}", f"augment.out={out}", 'augment.splits=["val_seen"]']
    overrides += ["augment.noise_copies=2"] + [
        f"augment.paraphrase.{k}={json.dumps(v)}" for k, v in _para(llm_url, tmp_path / "c.sqlite").items()
    ]
    cfg = load_stage_config(DEMO, "augment", AugmentConfig, overrides)
    assert isinstance(cfg.paraphrase, ParaphraseConfig)
    summary = run(cfg, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    src = {
        split: sum(
            pq.ParquetFile(p).metadata.num_rows for p in (demo_convert / "samples").glob(f"{split}-*.parquet")
        )
        for split in ("train", "val_seen", "val_unseen")
    }
    n = src["val_seen"]
    assert manifest["rows"]["val_seen"] == {
        "originals": n,
        "paraphrased": 2 * n,
        "noisy": 6 * n,
        "total": 9 * n,
    }
    for split in ("train", "val_unseen"):
        assert manifest["rows"][split] == {
            "originals": src[split],
            "paraphrased": 0,
            "noisy": 0,
            "total": src[split],
        }
    ds = datasets.load_dataset(str(out), "samples")
    assert {s: ds[s].num_rows for s in ds} == {s: manifest["rows"][s]["total"] for s in src}
    val = ds["val_seen"]
    assert set(val.unique("instruction_source")) == {"original", "fake-llm"}
    assert sum(1 for x in val["noise"] if x != "{}") == 6 * n
    assert summary["paraphrase"]["instructions_failed"] == 0
    frames = datasets.load_dataset(str(out), "frames")
    in_frames = sum(pq.ParquetFile(p).metadata.num_rows for p in (demo_convert / "frames").glob("*.parquet"))
    assert sum(frames[s].num_rows for s in frames) == in_frames


@pytest.mark.slow
def test_process_pool_writes_the_same_bytes(tmp_path: Path) -> None:
    """``-j 2`` (one task per samples shard, frames found through the shared index) = inline run."""
    corpus = write_tool_corpus(tmp_path / "in", shards=2)
    one = run(_cfg(corpus, tmp_path / "one"), progress=False)
    two = run(_cfg(corpus, tmp_path / "two"), progress=False, jobs=2)
    assert one["total"] == two["total"] == 3 * 2 * STEPS
    for i in range(2):
        rel = f"samples/train-{i:05d}-of-00002.parquet"
        assert sha256_file(tmp_path / "one" / rel) == sha256_file(tmp_path / "two" / rel)
