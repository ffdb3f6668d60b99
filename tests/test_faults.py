"""Faults that are not the episode's (issue "Faults that are not the episode's"): who is at fault decides
the outcome, everything is validated before the out dir is claimed, an out dir is ours or refused, a
stage's identity covers every byte it reads, one error boundary names the file, inputs are contained
and consistent, text is valid, and a Ray driver's death ends its cluster. Each test is one case of one
class; every test builds its own inputs."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_support import SIM, export, lerobot_table, render_demo, tiny_segformer
from typer.testing import CliRunner

from solnav.cli import app
from solnav.pipeline.config import from_dict, load_stage_config
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.lerobot import INFO_PATH
from solnav.stages.convert import ConvertConfig
from solnav.stages.convert import run as convert

from conftest import DEMO_MANIFEST, demo_overrides

SPLIT = "val_seen"
KEEP = ("observation.depth", "observation.semantic")
"""The exported features :func:`lerobot_table` names."""


def _error_line(output: str) -> str:
    (line,) = [x for x in output.splitlines() if x.startswith("error: ")]
    assert "Traceback" not in output
    return line


def _cli(*args: str) -> object:
    return CliRunner().invoke(app, list(args))


def _convert_args(demo_root: Path, out: Path | str, *extra: str) -> list[str]:
    sets = [*demo_overrides(demo_root, Path(out)), f"convert.splits=['{SPLIT}']", *extra]
    if out == "":
        sets[2] = 'convert.out=""'
    return ["run", "convert", str(DEMO_MANIFEST), "--json"] + [x for s in sets for x in ("--set", s)]


def _read_gz(path: Path) -> object:
    with gzip.open(path, "rt", encoding="utf-8") as fh:
        return json.load(fh)


def _write_gz(path: Path, doc: object) -> None:
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        json.dump(doc, fh)


@pytest.fixture()
def episodes(demo_root: Path, tmp_path: Path) -> Path:
    """A private copy of the demo's val_seen episode files (scenes stay shared)."""
    src = demo_root / "datasets" / "R2R_VLNCE_synthetic" / SPLIT
    shutil.copytree(src, tmp_path / "R2R" / SPLIT)
    return tmp_path / "R2R"


def _convert_copy(demo_root: Path, episodes: Path, out: Path, *extra: str) -> dict:
    sets = [
        f'convert.episodes="{episodes}"',
        f'convert.scenes="{demo_root / "scene_datasets"}"',
        f'convert.out="{out}"',
        f"convert.splits=['{SPLIT}']",
        *extra,
    ]
    convert(load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, sets), progress=False)
    return json.loads((out / "manifest.json").read_text())


def _reasons(manifest: dict) -> dict[str, str]:
    return {a["episode_id"]: a["reason"] for a in manifest["episodes"] if a["status"] == "skipped"}


# --- 1. who is at fault decides the outcome ----------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered(demo_root: Path) -> list:
    return render_demo(demo_root, "train", 2)


def _lerobot(data: Path, out: Path, **changes: object) -> dict:
    doc = {"dataset": "lerobot", "episodes": data, "out": out, "splits": ["train"], "sim": SIM}
    table = lerobot_table(**changes.pop("lerobot", {}))
    return convert(from_dict(ConvertConfig, {**doc, **changes, "lerobot": table}, "convert"), progress=False)


def test_a_segmenter_that_cannot_load_stops_the_job_before_anything_is_written(
    rendered: list, tmp_path: Path
) -> None:
    data = export(tmp_path / "data", rendered, version="v3.0", keep=KEEP)
    model = tmp_path / "seg"  # not there yet: what the shipped manifest meets offline
    changes = {"lerobot": {"semantic": "", "segment": {"model": str(model)}}}
    with pytest.raises(SetupError, match="segment.model: cannot load"):
        _lerobot(data, tmp_path / "out", **changes)
    assert not (tmp_path / "out").exists()  # nothing claimed, nothing cached as done
    tiny_segformer(model)  # the model becomes available: the rerun converts, it is not "up to date"
    summary = _lerobot(data, tmp_path / "out", **changes)
    assert summary["converted"] == 2 and summary["samples"] > 0
    with (model / "config.json").open("a") as fh:  # the model's files are inputs too
        fh.write("\n")
    with pytest.raises(PipelineError, match=rf"input {model / 'config.json'} changed"):
        _lerobot(data, tmp_path / "out", **changes)


def test_a_missing_decoding_library_is_the_environments_fault(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from solnav.pipeline.lerobot import check_decoders

    monkeypatch.setitem(sys.modules, "av", None)  # import av raises ImportError
    with pytest.raises(SetupError, match="lerobot.decoder 'pyav' needs av"):
        check_decoders({"video"}, "pyav")
    check_decoders({"array"}, "pyav")  # nothing to decode: nothing needed


def test_a_missing_ray_is_refused_with_the_options(monkeypatch: pytest.MonkeyPatch) -> None:
    from solnav.pipeline import stage

    monkeypatch.setattr(stage, "find_spec", lambda name: None)
    with pytest.raises(SetupError, match="--executor ray: ray is not installed"):
        stage.check_options("ray", 2)
    stage.check_options("local", 2)


def test_a_setting_the_backend_refuses_stops_before_the_out_dir(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    res = _cli(*_convert_args(demo_root, out, "convert.sim.sparse_rays=0"))
    assert res.exit_code == 2 and "sim.sparse_rays: must be >= 1" in _error_line(res.output)
    assert not out.exists()


def test_an_eval_model_that_cannot_load_stops_before_the_out_dir(demo_root: Path, tmp_path: Path) -> None:
    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{tmp_path / "e"}"',
        'eval.policies=["forward"]',
        'eval.sim.render="full"',
        f'eval.segment.model="{tmp_path / "no-model"}"',
    ]
    res = _cli("run", "eval", str(DEMO_MANIFEST), *[x for s in sets for x in ("--set", s)])
    assert res.exit_code == 2 and "segment.model: cannot load" in _error_line(res.output)
    assert not (tmp_path / "e").exists()


def test_every_episode_skipped_at_plan_time_is_refused_naming_the_reasons(
    rendered: list, tmp_path: Path
) -> None:
    data = export(tmp_path / "data", rendered, version="v3.0", keep=KEEP)
    with pytest.raises(PipelineError, match=r"nothing to convert .* \(missing_feature 2\)"):
        _lerobot(data, tmp_path / "out", lerobot={"rgb": "observation.images.front"})
    assert not (tmp_path / "out").exists()


# --- 2. validate everything, then claim --------------------------------------------------------------------


def test_an_invalid_colour_table_fails_before_the_claim_and_can_be_fixed_in_place(
    demo_root: Path, episodes: Path, tmp_path: Path
) -> None:
    table = tmp_path / "colors.toml"
    table.write_text('fallback = "gray"\n[[rules]]\nname = "red"\nh = [350, 10, 3]\n')
    out = tmp_path / "c"
    with pytest.raises(PipelineError, match=rf"{table}"):
        _convert_copy(demo_root, episodes, out, f'convert.color_table="{table}"', "convert.limit=1")
    assert not out.exists()
    shutil.copy(Path(__file__).parents[1] / "pipeline" / "data" / "colors_default.toml", table)
    manifest = _convert_copy(demo_root, episodes, out, f'convert.color_table="{table}"', "convert.limit=1")
    assert manifest["counts"]["converted"] == 1


def test_a_claim_without_results_is_replaced_when_an_input_is_fixed(tiny_demo_out: tuple[Path, Path]) -> None:
    """A fault only a unit meets (a corrupt scene file) stops the job after the claim; fixing the file
    in place then converts: the claim holds no result, so nothing can mix and it is not refused."""
    root, out = tiny_demo_out
    glb = next((root / "scene_datasets").rglob("*.glb"))
    good = glb.read_bytes()
    glb.write_bytes(good[: len(good) // 3])
    sets = [*demo_overrides(root, out), "convert.splits=['train']", "convert.limit=1"]
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, sets)
    with pytest.raises(PipelineError, match=rf"{glb}: cannot load glb"):
        convert(cfg, progress=False)
    glb.write_bytes(good)
    assert convert(cfg, progress=False)["converted"] == 1
    glb.write_bytes(good + b"\0")  # with results, a changed input is refused as before
    with pytest.raises(PipelineError, match="was written from other input files"):
        convert(cfg, progress=False)


# --- 3. an out dir is ours or it is refused ----------------------------------------------------------------


def test_an_empty_out_is_an_error(demo_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "README.md").write_text("mine\n")
    res = _cli(*_convert_args(demo_root, ""))
    assert res.exit_code == 2
    assert _error_line(res.output) == "error: convert.out: expected a path, got an empty string"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]


@pytest.mark.parametrize(
    ("stage", "key"),
    [("augment", "out"), ("augment", "input"), ("train", "out"), ("train", "data"), ("train", "model"),
     ("eval", "out"), ("eval", "episodes"), ("eval", "checkpoint"), ("eval", "scenes")],
)  # fmt: skip
def test_an_empty_path_is_an_error_for_every_path_key(stage: str, key: str) -> None:
    """Every key that names a path or a model, optional ones included: "" is never the current dir."""
    from solnav.eval.run import EvalConfig
    from solnav.stages.augment import AugmentConfig
    from solnav.train.run import TrainConfig

    cls = {"augment": AugmentConfig, "train": TrainConfig, "eval": EvalConfig}[stage]
    value = '[""]' if key == "data" else '""'
    with pytest.raises(PipelineError, match=rf"{stage}\.{key}(\[0\])?: expected .*, got an empty string"):
        load_stage_config(DEMO_MANIFEST, stage, cls, [f"{stage}.{key}={value}"])


def test_a_folder_of_someone_elses_files_is_refused_naming_them(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "README.md").write_text("my notes\n")
    res = _cli(*_convert_args(demo_root, out, "convert.limit=1"))
    assert res.exit_code == 2
    line = _error_line(res.output)
    assert "holds files this project did not write (README.md)" in line
    assert (out / "README.md").read_text() == "my notes\n" and sorted(p.name for p in out.iterdir()) == [
        "README.md"
    ]


def test_a_foreign_config_json_is_named_not_read_as_none(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "other"
    out.mkdir()
    (out / "config.json").write_text('{"lr": 0.1}')
    res = _cli(*_convert_args(demo_root, out, "convert.limit=1"))
    line = _error_line(res.output)
    assert res.exit_code == 2 and "not written by solnav-pipeline" in line and "None" not in line


def test_another_stages_output_is_refused_by_train_and_eval(demo_convert: Path, tmp_path: Path) -> None:
    from solnav.eval.run import check_eval_out
    from solnav.pipeline.outdir import check_out_dir

    with pytest.raises(PipelineError, match=r"holds a convert output \(config.json"):
        check_out_dir(demo_convert, "train", claim="train_config.json")
    with pytest.raises(PipelineError, match=r"holds a convert output .*, not an eval output"):
        check_eval_out(demo_convert)
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "notes.txt").write_text("x")
    with pytest.raises(PipelineError, match=r"holds files this project did not write \(notes.txt\)"):
        check_eval_out(tmp_path / "e")


# --- 4. identity covers every byte a stage reads ---------------------------------------------------------


def _edit_instruction(shard: Path) -> None:
    table = pq.read_table(shard)
    text = table.column("instruction").to_pylist()
    text[0] = text[0] + " (edited)"
    i = table.schema.get_field_index("instruction")
    pq.write_table(table.set_column(i, table.schema.field(i), pa.array(text, pa.string())), shard)


def test_train_is_never_already_trained_on_an_edited_shard(demo_convert: Path, tmp_path: Path) -> None:
    from solnav.train.identity import data_fingerprints, finished_run, model_fingerprints
    from solnav.train.identity import train_identity as config_hash
    from solnav.train.run import TrainConfig

    corpus = tmp_path / "corpus"
    shutil.copytree(demo_convert, corpus)
    cfg = TrainConfig(data=[corpus], out=tmp_path / "train")
    chash = config_hash(cfg)
    (tmp_path / "train").mkdir()
    record = {
        "stage": "train",
        "config_hash": chash,
        "data_sha256": data_fingerprints(cfg.data, cfg.out),
        "model_sha256": model_fingerprints(cfg.model, cfg.out),
    }
    (tmp_path / "train" / "train_config.json").write_text(json.dumps(record))
    (tmp_path / "train" / "metrics.json").write_text(json.dumps({"summary": {"steps": 1}}))
    assert finished_run(cfg, chash)["skipped"] == "already trained with this config"
    other = TrainConfig(data=[corpus], out=tmp_path / "train", batch_size=4)
    with pytest.raises(PipelineError, match="holds a train run with config hash"):
        finished_run(other, config_hash(other))
    shard = sorted((corpus / "samples").glob("train-*.parquet"))[0]
    _edit_instruction(shard)  # manifest.json unchanged
    with pytest.raises(PipelineError, match=rf"input data0/samples/{shard.name} changed"):
        finished_run(cfg, chash)
    (tmp_path / "train" / "metrics.json").unlink()  # a run that stopped before its first checkpoint
    assert finished_run(other, config_hash(other)) is None  # is trained again, not refused


def test_eval_identity_covers_the_whole_checkpoint_and_the_offline_corpus(
    demo_root: Path, demo_convert: Path, tmp_path: Path
) -> None:
    from solnav.eval.config import EvalConfig
    from solnav.eval.policy_eval import _input_files

    ck = tmp_path / "ck"
    (ck / "tokenizer").mkdir(parents=True)
    (ck / "tokenizer" / "vocab.txt").write_text("a\n")
    (ck / "checkpoints").mkdir()
    (ck / "checkpoints" / "optimizer.pt").write_text("x")
    cfg = EvalConfig(
        episodes=demo_root / "datasets" / "R2R_VLNCE_synthetic",
        scenes=demo_root / "scene_datasets",
        split=SPLIT,
        checkpoint=ck,
        offline=demo_convert,
    )
    files = set(_input_files(cfg, "checkpoint", []))
    assert ck / "tokenizer" / "vocab.txt" in files and ck / "checkpoints" / "optimizer.pt" not in files
    assert set((demo_convert / "samples").glob("*.parquet")) <= files
    swapped = set(_input_files(cfg, "checkpoint:grids_swapped", []))  # an ablation: the same, and
    assert files <= swapped and set((demo_convert / "frames").glob("*.parquet")) <= swapped  # its donors


def test_an_eval_out_with_an_ablation_policy_directory_is_ours(tmp_path: Path) -> None:
    from solnav.eval.run import check_eval_out

    (tmp_path / "e" / "checkpoint-grids_swapped").mkdir(parents=True)
    check_eval_out(tmp_path / "e")  # the directory eval.policies ``checkpoint:grids_swapped`` writes


# --- 5. one error boundary names the file ------------------------------------------------------------------


def test_an_option_error_is_one_line(demo_root: Path, tmp_path: Path) -> None:
    res = _cli(*_convert_args(demo_root, tmp_path / "o"), "-j", "abc")
    assert res.exit_code == 2
    line = _error_line(res.output)
    assert line.startswith("error: Invalid value for '-j' / '--jobs'") and "integer" in line
    assert "╭" not in res.output and len(res.output.strip().splitlines()) == 1
    missing = _cli("push")
    assert missing.exit_code == 2 and "Missing argument" in _error_line(missing.output)


def test_a_full_disk_names_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from solnav.pipeline import shards

    def full(self: object, *args: object, **kwargs: object) -> None:
        raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full)
    table = pa.table({"sample_id": ["a"], "step": pa.array([0], pa.int32())})
    schema = pa.schema([pa.field("sample_id", pa.string()), pa.field("step", pa.int32())])
    with pytest.raises(PipelineError, match=r"samples/x.parquet: cannot write \(Error writing bytes"):
        shards.write_shard(tmp_path, "samples/x.parquet", [table], schema, shards.WriterOptions())
    assert not list((tmp_path / "samples").iterdir())  # no temporary left

    def no_space(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", no_space)
    with pytest.raises(PipelineError, match=r"m.json: cannot write \(No space left on device\)"):
        shards.write_json_atomic(tmp_path / "m.json", {})


def test_a_file_size_limit_is_one_line_naming_a_file(tiny_demo_out: tuple[Path, Path]) -> None:
    """A real EFBIG: convert under ``ulimit -f``, as a separate process."""
    import resource
    import subprocess
    import sys

    root, out = tiny_demo_out

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))

    cmd = [sys.executable, "-m", "solnav.cli", *_convert_args(root, out)]
    env = {**__import__("os").environ, "SOLNAV_CACHE": str(out.parent / "cache")}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, preexec_fn=limit, env=env)
    assert done.returncode == 2, done.stderr[-2000:]
    line = _error_line(done.stderr)
    assert str(out) in line and "File too large" in line


@pytest.fixture()
def tiny_demo_out(tmp_path: Path) -> tuple[Path, Path]:
    from solnav.pipeline.demo.generate import generate

    root = tmp_path / "demo"
    generate(root, scenes=1, episodes_per_scene=3, seed=5, fmt="r2r", progress=False)
    return root, tmp_path / "out"


def test_a_truncated_frames_shard_in_augment_is_named(demo_convert: Path, tmp_path: Path) -> None:
    from solnav.stages.augment import AugmentConfig
    from solnav.stages.augment import run as augment

    bad = tmp_path / "bad"
    shutil.copytree(demo_convert, bad)
    shard = sorted((bad / "frames").glob("train-*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:1000])
    sets = [f'augment.input="{bad}"', f'augment.out="{tmp_path / "a"}"']
    with pytest.raises(PipelineError, match=rf"{shard}: not a readable Parquet file"):
        augment(load_stage_config(DEMO_MANIFEST, "augment", AugmentConfig, sets), progress=False)


def test_push_names_a_corrupt_manifest_and_checks_shards_and_repo_id(
    demo_convert: Path, tmp_path: Path
) -> None:
    corpus = tmp_path / "c"
    shutil.copytree(demo_convert, corpus)
    ok = _cli("push", str(corpus), "someone/solnav-demo", "--dry-run", "--json")
    assert ok.exit_code == 0, ok.output
    bad_id = _cli("push", str(corpus), "not a repo id!", "--dry-run")
    assert bad_id.exit_code == 2 and "is not a valid Hub repo id" in _error_line(bad_id.output)
    shard = sorted((corpus / "samples").glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:500])
    truncated = _cli("push", str(corpus), "someone/solnav-demo", "--dry-run")
    assert truncated.exit_code == 2 and f"{shard}: differs from manifest.json" in _error_line(
        truncated.output
    )
    shard.unlink()
    missing = _cli("push", str(corpus), "someone/solnav-demo", "--dry-run")
    assert missing.exit_code == 2 and f"{shard}: missing" in _error_line(missing.output)
    (corpus / "manifest.json").write_text("{not json")
    corrupt = _cli("push", str(corpus), "someone/solnav-demo", "--dry-run")
    assert corrupt.exit_code == 2 and "manifest.json: malformed JSON" in _error_line(corrupt.output)


def test_an_unknown_peft_type_and_a_deleted_spec_are_named(demo_checkpoint: Path, tmp_path: Path) -> None:
    from solnav.pipeline.policy.checkpoint import Policy

    ck = tmp_path / "ck"
    shutil.copytree(demo_checkpoint, ck)
    config = json.loads((ck / "adapter_config.json").read_text())
    (ck / "adapter_config.json").write_text(json.dumps({**config, "peft_type": "NO_SUCH_ADAPTER"}))
    with pytest.raises(PipelineError, match=r"adapter_config.json: field 'peft_type': 'NO_SUCH_ADAPTER'"):
        Policy.from_pretrained(ck, device="cpu")
    (ck / "adapter_config.json").write_text(json.dumps(config))
    (ck / "observation_spec.json").unlink()
    with pytest.raises(PipelineError, match=r"observation_spec.json: missing"):
        Policy.from_pretrained(ck, device="cpu")


def test_a_zero_row_samples_shard_trains_with_the_rest(demo_convert: Path, tmp_path: Path) -> None:
    from solnav.pipeline.corpus import Corpus
    from solnav.pipeline.shards import SAMPLES_SCHEMA
    from solnav.train.data import load_samples

    corpus = tmp_path / "c"
    shutil.copytree(demo_convert, corpus)
    before = sum(pq.read_metadata(f).num_rows for f in (corpus / "samples").glob("train-*.parquet"))
    pq.write_table(SAMPLES_SCHEMA.empty_table(), corpus / "samples" / "train-00009-of-00010.parquet")
    assert len(load_samples([Corpus.open(corpus)], "train")) == before


# --- manifests and settings -----------------------------------------------------------------------------


def test_a_table_that_is_a_value_or_misspelled_is_refused(tmp_path: Path) -> None:
    manifest = tmp_path / "m.toml"
    manifest.write_text("convert = 5\n")
    with pytest.raises(PipelineError, match=r"convert: expected a \[convert\] table, got 5"):
        load_stage_config(manifest, "convert", ConvertConfig)
    manifest.write_text('[convrt]\nout = "x"\n[convert]\nepisodes = "e"\nout = "o"\nscenes = "s"\n')
    with pytest.raises(PipelineError, match=r"unknown table \[convrt\]"):
        load_stage_config(manifest, "convert", ConvertConfig)
    manifest.write_text("[convert]\nx = " + "[" * 2000 + "]" * 2000 + "\n")
    with pytest.raises(PipelineError, match="nested too deeply"):
        load_stage_config(manifest, "convert", ConvertConfig)


# --- 6. containment and consistency ------------------------------------------------------------------------


def test_scene_ids_outside_the_scenes_root_and_inconsistent_gt_locations_are_skipped(
    demo_root: Path, episodes: Path, tmp_path: Path
) -> None:
    ep_file, gt_file = episodes / SPLIT / f"{SPLIT}.json.gz", episodes / SPLIT / f"{SPLIT}_gt.json.gz"
    doc, gt = _read_gz(ep_file), _read_gz(gt_file)
    eps = sorted(doc["episodes"], key=lambda e: int(e["episode_id"]))
    ids = [str(e["episode_id"]) for e in eps]
    eps[0]["scene_id"] = "../../../../etc/passwd"
    eps[1]["scene_id"] = "/etc/passwd"
    gt[ids[2]]["locations"] = gt[ids[2]]["locations"][: len(gt[ids[2]]["locations"]) // 4]  # truncated
    gt[ids[3]]["locations"] = [[x + 500.0, y, z] for x, y, z in gt[ids[3]]["locations"]]  # far away
    _write_gz(ep_file, {**doc, "episodes": eps})
    _write_gz(gt_file, gt)
    reasons = _reasons(_convert_copy(demo_root, episodes, tmp_path / "c"))
    assert reasons[ids[0]] == reasons[ids[1]] == "scene_outside_root"
    assert reasons[ids[2]] == reasons[ids[3]] == "bad_locations"
    assert len(reasons) == 4


def test_lerobot_lengths_and_truncated_data_files_skip_their_episode(rendered: list, tmp_path: Path) -> None:
    data = export(tmp_path / "data", rendered, version="v2.1", per_root=True, keep=KEEP)
    roots = sorted(p.parent.parent for p in data.glob(f"*/*/{INFO_PATH}"))
    meta = roots[0] / "meta" / "episodes.jsonl"
    row = json.loads(meta.read_text())
    meta.write_text(json.dumps({**row, "length": row["length"] + 3}) + "\n")
    summary = _lerobot(data, tmp_path / "a")
    assert summary["skipped_by_reason"] == {"length_mismatch": 1} and summary["converted"] == 1
    meta.write_text((json.dumps(row) + "\n") * 2)  # one episode listed twice: the metadata is wrong
    with pytest.raises(PipelineError, match=r"episode_index 0 is listed twice"):
        _lerobot(data, tmp_path / "dup")
    meta.write_text(json.dumps(row) + "\n")
    parquet = next(roots[1].glob("data/*/*.parquet"))
    parquet.write_bytes(parquet.read_bytes()[:300])
    summary = _lerobot(data, tmp_path / "b")
    assert summary["skipped_by_reason"] == {"bad_file": 1} and summary["converted"] == 1


# --- 7. text is valid --------------------------------------------------------------------------------------


def test_an_instruction_that_is_not_valid_text_is_skipped(
    demo_root: Path, episodes: Path, tmp_path: Path
) -> None:
    ep_file = episodes / SPLIT / f"{SPLIT}.json.gz"
    doc = _read_gz(ep_file)
    doc["episodes"][0]["instruction"]["instruction_text"] = "walk past the \ud800 sofa"
    _write_gz(ep_file, doc)
    manifest = _convert_copy(demo_root, episodes, tmp_path / "c")
    eid = str(doc["episodes"][0]["episode_id"])
    assert _reasons(manifest) == {eid: "bad_text"} and manifest["counts"]["converted"] > 0


def test_deeply_nested_json_is_refused_naming_the_file(demo_root: Path, episodes: Path) -> None:
    from solnav.pipeline.episodes import read_split

    ep_file = episodes / SPLIT / f"{SPLIT}.json.gz"
    for depth in (100, 100_000):  # below and above the interpreter's recursion limit
        with gzip.open(ep_file, "wt") as fh:
            fh.write('{"episodes": ' + "[" * depth + "]" * depth + "}")
        with pytest.raises(PipelineError, match=rf"{ep_file}: JSON nested deeper than 64 levels"):
            read_split("r2r", episodes, SPLIT, demo_root / "scene_datasets")


def test_deep_json_in_a_prompt_file_or_a_colour_table_is_one_line(tmp_path: Path) -> None:
    from solnav.pipeline.obs.colors import load_color_table

    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    res = _cli("prompt", str(deep))
    assert res.exit_code == 2 and f"{deep}: JSON nested deeper" in _error_line(res.output)
    with pytest.raises(PipelineError, match=f"{deep}: cannot parse colour table: JSON nested deeper"):
        load_color_table(deep)


def test_a_lerobot_json_task_without_its_field_or_truncated_is_skipped(
    rendered: list, tmp_path: Path
) -> None:
    from solnav.pipeline.lerobot import EpisodeData

    tasks = ['{"text": "go to the kitchen"}', '{"instruction": "go to the kit']
    changed = [(ep, EpisodeData(task, data.columns)) for (ep, data), task in zip(rendered, tasks)]
    data = export(tmp_path / "data", [*changed, rendered[0]], version="v3.0", keep=KEEP)
    summary = _lerobot(data, tmp_path / "out")
    assert summary["skipped_by_reason"] == {"bad_task": 2} and summary["converted"] == 1


def test_a_lerobot_task_that_is_not_valid_text_is_skipped(rendered: list, tmp_path: Path) -> None:
    """The same text rule for recorded input: a ``\\ud800`` escape in ``tasks.jsonl`` is ``bad_text``."""
    from solnav.pipeline.lerobot import EpisodeData

    (ep, data), rest = rendered[0], rendered[1:]
    bad = EpisodeData("walk past the \ud800 sofa", data.columns)
    summary = _lerobot(
        export(tmp_path / "data", [(ep, bad), *rest], version="v2.1", keep=KEEP), tmp_path / "o"
    )
    assert summary["skipped_by_reason"] == {"bad_text": 1} and summary["converted"] == len(rest)


# --- 8. Ray: a driver's death ends the cluster it started --------------------------------------------------


@pytest.mark.slow
def test_a_killed_ray_driver_takes_its_local_cluster_with_it(demo_root: Path, tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")
    slow = ("convert.shards=4", "convert.splits=['train']", "convert.sim.render='full'")
    args = [*_convert_args(demo_root, tmp_path / "c", *slow), "--executor", "ray", "-j", "2"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    driver = subprocess.Popen(
        [sys.executable, "-m", "solnav.cli", *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env,
    )  # fmt: skip
    proc = psutil.Process(driver.pid)
    deadline = time.time() + 300
    family: list = []
    while not any("ray::" in " ".join(p.cmdline()) for p in family if p.is_running()):
        assert time.time() < deadline and driver.poll() is None, "no Ray worker started"
        time.sleep(0.5)
        family = proc.children(recursive=True)
    time.sleep(1.0)
    family = proc.children(recursive=True)
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    _, alive = psutil.wait_procs(family, timeout=10)
    names = [(p.pid, p.name()) for p in alive if p.is_running()]
    for p in alive:
        p.kill()
    assert not names, f"processes outlived the driver by 10 s: {names}"
