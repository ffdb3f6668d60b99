"""``convert`` of LeRobot-format datasets: the demo's frames exported to LeRobot give exactly convert's
grids; resume, determinism, ``-j 2``, bad records, the shipped manifest, and train / eval's spec check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_support import SIM, export, lerobot_table, render_demo, tiny_segformer
from typer.testing import CliRunner

from solnav.cli import app
from solnav.pipeline.config import from_dict
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.lerobot import INFO_PATH
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.spec import ObservationSpec, check_spec
from solnav.stages.convert import ConvertConfig, run
from solnav.train.data import open_corpora

REPO = Path(__file__).resolve().parents[1]
N = 3
POSES = {"position": "observation.position", "yaw": "observation.yaw"}
GRID_COLUMNS = [f"{f}_{r}" for f in ("depth", "semantic", "color") for r in (6, 4, 2)]


@pytest.fixture(scope="module")
def rendered(demo_root: Path) -> list:
    return render_demo(demo_root, "train", N)


@pytest.fixture(scope="module")
def reference(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same episodes converted from R2R-CE in the simulator, with the export's camera."""
    out = tmp_path_factory.mktemp("reference")
    ds = demo_root / "datasets" / "R2R_VLNCE_synthetic"
    cfg = {"episodes": ds, "scenes": demo_root / "scene_datasets", "out": out, "splits": ["train"]}
    run(
        from_dict(ConvertConfig, {**cfg, "limit": N, "share_paths": False, "sim": SIM}, "convert"),
        progress=False,
    )
    return out


def _convert(data: Path, out: Path, **changes: object) -> dict:
    table = lerobot_table(**changes.pop("lerobot", {}))
    doc = {
        "dataset": "lerobot",
        "episodes": data,
        "out": out,
        "splits": ["train"],
        "sim": SIM,
        "lerobot": table,
    }
    return run(from_dict(ConvertConfig, {**doc, **changes}, "convert"), progress=False)


def _frames(out: Path) -> dict[str, list[dict]]:
    """Frames rows by episode id (through the manifest's frames_key)."""
    manifest = json.loads((out / "manifest.json").read_text())
    rows = pq.read_table(sorted((out / "frames").glob("*.parquet"))).to_pylist()
    keys = {a["episode_id"]: a["frames_key"] for a in manifest["episodes"] if a["status"] == "converted"}
    return {
        eid: sorted((r for r in rows if r["frames_key"] == k), key=lambda r: r["step"])
        for eid, k in keys.items()
    }


def _prompts(out: Path) -> list[str]:
    rows = pq.read_table(sorted((out / "samples").glob("*.parquet")), columns=["prompt", "step"]).to_pylist()
    return sorted(r["prompt"] for r in rows)


@pytest.mark.parametrize(
    ("version", "per_root", "lerobot"),
    [
        ("v2.1", True, POSES),
        ("v3.0", False, POSES),
        ("v3.0", False, {**POSES, "actions_from": "poses"}),
    ],
    ids=["v2.1-per-trajectory-roots", "v3.0-one-root", "v3.0-actions-from-poses"],
)
def test_grids_match_convert_on_the_same_frames(
    rendered: list, reference: Path, tmp_path: Path, version: str, per_root: bool, lerobot: dict
) -> None:
    keep = ("observation.depth", "observation.semantic", "observation.position", "observation.yaw")
    data = export(tmp_path / "data", rendered, version=version, keep=keep, per_root=per_root)
    summary = _convert(data, tmp_path / "out", lerobot=lerobot)
    assert summary["converted"] == N and summary["skipped"] == 0
    ref, got = _frames(reference), _frames(tmp_path / "out")
    ids = sorted(got, key=lambda e: int(e.split("/")[-2 if per_root else -1]))
    for (ep, _), eid in zip(rendered, ids):
        a, b = ref[ep.episode_id], got[eid]
        assert len(a) == len(b) == len(ep.gt_actions)
        for col in [*GRID_COLUMNS, "action", "position", "yaw"]:
            assert [r[col] for r in a] == [r[col] for r in b], col
    assert _prompts(reference) == _prompts(tmp_path / "out")  # same grids, actions and instructions


def test_recorded_depth_is_clipped_as_the_spec_says(rendered: list, demo_root: Path, tmp_path: Path) -> None:
    """Recorded depth outside the camera's range is clipped like a simulator's: frames exported with a
    0-10 m range and read with a 0.5-2 m camera give the grids of the simulator rendering with it."""
    narrow = {**SIM, "camera": {**SIM["camera"], "min_depth": 0.5, "max_depth": 2.0}}
    data = export(
        tmp_path / "data", rendered, version="v3.0", keep=("observation.depth", "observation.semantic")
    )
    _convert(data, tmp_path / "out", sim=narrow)
    ds = demo_root / "datasets" / "R2R_VLNCE_synthetic"
    cfg = {
        "episodes": ds,
        "scenes": demo_root / "scene_datasets",
        "out": tmp_path / "ref",
        "splits": ["train"],
    }
    run(
        from_dict(ConvertConfig, {**cfg, "limit": N, "share_paths": False, "sim": narrow}, "convert"),
        progress=False,
    )
    ref, got = _frames(tmp_path / "ref"), _frames(tmp_path / "out")
    ids = sorted(got, key=lambda e: int(e.split("/")[-1]))
    depth_columns = [c for c in GRID_COLUMNS if c.startswith("depth")]
    for (ep, _), eid in zip(rendered, ids, strict=True):
        for col in depth_columns:
            assert [r[col] for r in ref[ep.episode_id]] == [r[col] for r in got[eid]], col
    cells = [v for rows in got.values() for r in rows for v in r["depth_6"]]
    assert max(cells) == 2.0 and all(v == 0.0 or 0.5 <= v <= 2.0 for v in cells)


def test_video_rgb_with_model_semantics_and_train_eval_accept(
    rendered: list, reference: Path, tmp_path: Path
) -> None:
    model = tiny_segformer(tmp_path / "seg")
    data = export(tmp_path / "data", rendered[:2], version="v3.0", rgb="video")
    changes = {"depth": "", "semantic": "", "segment": {"model": str(model), "batch_size": 4}}
    summary = _convert(data, tmp_path / "out", lerobot=changes)
    assert summary["converted"] == 2 and summary["timing"]["segment_s"] > 0
    corpus = Corpus.open(tmp_path / "out")
    spec = corpus.spec
    assert spec.render == "source" and spec.backend == "lerobot" and spec.depth_source == "none"
    assert spec.semantic_source == f"model:{model.name}"  # no local path published
    frames = pq.read_table(sorted((tmp_path / "out" / "frames").glob("*.parquet"))).to_pylist()
    assert all(v == 0.0 for r in frames for v in r["depth_6"])
    assert {v for r in frames for v in r["semantic_6"]} <= {*MPCAT40, "unknown"}
    assert corpus.num_samples("train") == sum(len(d.columns["action"]) for _, d in rendered[:2])
    # train: one observation spec per model (two such corpora train together, a simulator corpus not)
    shutil.copytree(tmp_path / "out", tmp_path / "copy")
    assert len(open_corpora([tmp_path / "out", tmp_path / "copy"])) == 2
    with pytest.raises(PipelineError, match="has observation spec"):
        open_corpora([tmp_path / "out", reference])
    # eval in a simulator: refused on render / semantic / depth source unless allowed by name
    sim = ObservationSpec.from_settings(
        spec.sim_config(), spec.resolutions, spec.color_table_object(), spec.prompt
    )
    with pytest.raises(PipelineError, match="observation spec key 'depth_source'"):
        check_spec(spec, sim, what="eval", reference="checkpoint", key_prefix="eval.")
    allow = ["render", "semantic_source", "depth_source"]
    passed = check_spec(spec, sim, what="eval", reference="checkpoint", allow=allow)
    assert {p["key"] for p in passed} == set(allow)


def test_resume_deterministic_and_two_workers(rendered: list, tmp_path: Path) -> None:
    keep = ("observation.depth", "observation.semantic")
    data = export(tmp_path / "data", rendered, version="v2.1", keep=keep, per_root=True)
    first = _convert(data, tmp_path / "a", shards=2)
    assert first["shards_written"] == 2
    assert _convert(data, tmp_path / "a", shards=2)["status"].startswith("up to date")
    record = next((tmp_path / "a").glob("**/*train-00001-of-00002*.json"), None)
    assert record is not None
    record.unlink()
    resumed = _convert(data, tmp_path / "a", shards=2)
    assert resumed["shards_reused"] == 1 and resumed["shards_written"] == 1
    cfg = {"dataset": "lerobot", "episodes": data, "out": tmp_path / "b", "splits": ["train"], "shards": 2}
    cfg = from_dict(ConvertConfig, {**cfg, "sim": SIM, "lerobot": lerobot_table()}, "convert")
    run(cfg, progress=False, jobs=2)
    sha = [
        {s["path"]: s["sha256"] for s in json.loads((d / "manifest.json").read_text())["shards"]}
        for d in (tmp_path / "a", tmp_path / "b")
    ]
    assert sha[0] == sha[1] and len(sha[0]) == 4


def test_shipped_manifest_bad_records_and_one_line_errors(rendered: list, tmp_path: Path) -> None:
    """manifests/lerobot_vlnce.toml on InternNav's layout (one v2.1 root per trajectory, RGB only)."""
    data = tmp_path / "r2r"
    export(data, rendered, version="v2.1", per_root=True)
    roots = sorted(p.parent.parent for p in data.glob(f"*/*/{INFO_PATH}"))
    bad_action, no_rgb = roots[0], roots[1]
    path = next(bad_action.glob("data/*/*.parquet"))
    table = pq.read_table(path)
    actions = table.column("action").to_pylist()
    actions[3] = [7]
    column = pa.array(actions, table.schema.field("action").type)
    pq.write_table(table.set_column(table.column_names.index("action"), "action", column), path)
    info = json.loads((no_rgb / INFO_PATH).read_text())
    info["features"]["rgb"] = info["features"].pop("observation.images.rgb")
    (no_rgb / INFO_PATH).write_text(json.dumps(info))
    model = tiny_segformer(tmp_path / "seg")
    sets = [
        f'convert.episodes="{data}"', f'convert.out="{tmp_path / "out"}"', "convert.shards=1",
        "convert.sim.camera.width=60", "convert.sim.camera.height=60", "convert.sim.camera.hfov_deg=90.0",
        f'convert.lerobot.segment.model="{model}"', 'convert.lerobot.segment.device="cpu"',
    ]  # fmt: skip
    args = ["run", "convert", str(REPO / "manifests" / "lerobot_vlnce.toml"), "--json"]
    result = CliRunner().invoke(app, [*args, *[a for s in sets for a in ("--set", s)]])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["converted"] == N - 2
    assert summary["skipped_by_reason"] == {"action_out_of_range": 1, "missing_feature": 1}
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert len(manifest["episodes"]) == N and manifest["observation_spec"]["prompt"]["depth"] is False
    detail = next(a["detail"] for a in manifest["episodes"] if a.get("reason") == "action_out_of_range")
    assert "row 3: value 7 is not in action_map" in detail
    for name in ("manifest.json", "README.md"):  # published files name no local path
        assert str(tmp_path) not in (tmp_path / "out" / name).read_text()
    (no_rgb / INFO_PATH).write_text("{broken")
    result = CliRunner().invoke(app, [*args, *[a for s in sets for a in ("--set", s)]])
    assert result.exit_code == 2 and "info.json: malformed JSON" in result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_train_runs_on_a_lerobot_corpus_and_keeps_its_spec(rendered: list, tmp_path: Path) -> None:
    """End to end: exported frames -> convert -> a few training steps; the checkpoint carries the spec
    (render source, dataset semantics and depth) that eval compares against."""
    from solnav.train.run import TrainConfig
    from solnav.train.run import run as train

    from train_support import TRAINED_PROMPT, tiny_bert

    keep = ("observation.depth", "observation.semantic")
    data = export(tmp_path / "data", rendered, version="v3.0", keep=keep)
    _convert(data, tmp_path / "corpus")
    cfg = TrainConfig(
        data=[tmp_path / "corpus"], out=tmp_path / "train", model=str(tiny_bert(tmp_path / "bert")),
        pooling="mean", head="mlp", max_length=256, batch_size=8, eval_batch_size=8, max_steps=4,
        eval_steps=4, logging_steps=2, eval_splits=["train"], prompt=TRAINED_PROMPT,
        length_stats_samples=8, max_train_samples=32, max_eval_samples=8,
    )  # fmt: skip
    train(cfg, progress=False)
    spec = ObservationSpec.from_dict(json.loads((tmp_path / "train" / "observation_spec.json").read_text()))
    assert spec.render == "source" and spec.semantic_source == "dataset"
    assert spec.depth_source == "dataset:observation.depth/1"


def test_eval_segments_a_robot_style_stream(
    demo_root: Path, demo_convert: Path, demo_checkpoint: Path, tmp_path: Path
) -> None:
    """eval.segment: the model's semantics replace the simulator's on every rendered frame; the spec
    comparison names it (and the render mode it needs) until allowed."""
    model = tiny_segformer(tmp_path / "seg")
    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"', f'eval.out="{tmp_path / "e"}"',
        f'eval.checkpoint="{demo_checkpoint}"', 'eval.policies=["checkpoint"]', "eval.limit=1",
        "eval.max_steps=3", "eval.maps=0", f'eval.segment.model="{model}"',
        f'eval.offline="{demo_convert}"', "eval.offline_limit=4",
    ]  # fmt: skip
    args = ["run", "eval", str(REPO / "manifests" / "demo.toml"), "--json"]

    def invoke(*extra: str) -> object:
        return CliRunner().invoke(app, [*args, *[a for s in [*sets, *extra] for a in ("--set", s)]])

    sparse = invoke('eval.sim.render="sparse"')
    assert sparse.exit_code == 2 and "eval.segment: the model needs full frames" in sparse.output
    refused = invoke()
    assert refused.exit_code == 2 and "observation spec key 'semantic_source'" in refused.output
    ok = invoke("eval.allow_spec_mismatch=['semantic_source']")
    assert ok.exit_code == 0, ok.output
    summary = json.loads((tmp_path / "e" / "summary.json").read_text())
    got = {m["key"]: m["eval"] for m in summary["spec_mismatches"]}
    assert got == {"semantic_source": "model:seg"}


@pytest.mark.slow
def test_ray_executor_gives_the_local_shards(rendered: list, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    data = export(tmp_path / "data", rendered, version="v3.0", keep=("observation.semantic",))
    shards = []
    for name, options in (("local", {}), ("ray", {"executor": "ray", "jobs": 2})):
        doc = {"dataset": "lerobot", "episodes": data, "out": tmp_path / name, "shards": 2, "sim": SIM}
        table = lerobot_table(depth="")
        run(from_dict(ConvertConfig, {**doc, "lerobot": table}, "convert"), progress=False, **options)
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        shards.append({s["path"]: s["sha256"] for s in manifest["shards"]})
    assert shards[0] == shards[1]
