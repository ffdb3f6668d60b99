"""The contract between stages: the observation spec travels convert -> augment -> train -> eval and
predict (refusing a differing setting, recording an allowed one), one corpus reader renders every sample
by one rule (noise included), the checkpoint loads outside the tool, and ``solnav`` is not shadowed by a
user's own ``train.py`` / ``eval.py`` / ``pipeline.py``."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from solnav.cli import app
from solnav.pipeline.config import load_stage_config
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import CHUNK_SIZE
from solnav.pipeline.obs.noise import NoiseConfig, apply_noise
from solnav.pipeline.obs.prompt import PromptConfig, frame_steps, render_prompt, shown_frames
from solnav.pipeline.shards import SAMPLES_SCHEMA
from solnav.pipeline.sim.base import SimConfig, resolve_sim
from solnav.pipeline.spec import LEGACY_CHUNK_SIZE, ObservationSpec, check_spec, config_key
from solnav.stages.augment import AugmentConfig
from solnav.stages.augment import run as augment
from solnav.stages.convert import ConvertConfig

from conftest import DEMO_MANIFEST, REPO, demo_overrides
from train_support import TRAINED_PROMPT


def _spec() -> ObservationSpec:
    return ObservationSpec.from_settings(resolve_sim(SimConfig()), [6, 4, 2], None, PromptConfig())


def test_spec_round_trip_differences_and_refusal() -> None:
    spec = _spec()
    doc = json.loads(json.dumps(spec.to_dict()))
    assert ObservationSpec.from_dict(doc) == spec
    assert spec.color_table_object().digest == spec.color_table
    other = spec.with_changes(actions=replace(spec.actions, turn_deg=30.0))
    assert spec.differences(other) == [("actions.turn_deg", 15.0, 30.0)]
    with pytest.raises(
        PipelineError, match=r"^eval.sim.actions.turn_deg: eval has 30.0, checkpoint ck has 15.0"
    ):
        check_spec(spec, other, what="eval", reference="checkpoint ck", key_prefix="eval.")
    passed = check_spec(spec, other, what="eval", reference="ck", allow=["actions"])
    assert passed == [{"key": "actions.turn_deg", "ck": 15.0, "eval": 30.0}]
    # recorded, not compared: the backend and the noise
    assert not spec.differences(spec.with_changes(backend="habitat", noise=NoiseConfig(mask_semantic=0.1)))
    assert (
        config_key("camera.hfov_deg") == "sim.camera.hfov_deg"
        and config_key("prompt.style") == "prompt.style"
    )
    with pytest.raises(PipelineError, match="version 3 is not supported"):
        ObservationSpec.from_dict({**doc, "version": 3})
    # a version-1 spec (before semantic_source / depth_source) reads as simulator semantics and depth
    v1 = {k: v for k, v in doc.items() if k not in ("semantic_source", "depth_source")}
    assert ObservationSpec.from_dict({**v1, "version": 1}) == spec
    assert spec.semantic_source == spec.depth_source == "simulator"
    with pytest.raises(PipelineError, match="missing field 'camera'"):
        ObservationSpec.from_dict({k: v for k, v in doc.items() if k != "camera"})


def test_the_chunk_size_is_in_the_spec_and_the_schema() -> None:
    """One chunk size: the samples schema follows it, the spec records and compares it, and a spec
    written before it was recorded reads as 4 (so old corpora and checkpoints compare equal)."""
    spec = _spec()
    assert spec.chunk_size == CHUNK_SIZE == SAMPLES_SCHEMA.field("actions").type.list_size
    doc = json.loads(json.dumps(spec.to_dict()))
    old = ObservationSpec.from_dict({k: v for k, v in doc.items() if k != "chunk_size"})
    assert old == spec.with_changes(chunk_size=LEGACY_CHUNK_SIZE)
    other = spec.with_changes(chunk_size=CHUNK_SIZE + 4)
    assert spec.differences(other) == [("chunk_size", CHUNK_SIZE, CHUNK_SIZE + 4)]
    with pytest.raises(PipelineError, match=rf"^chunk_size: eval has {CHUNK_SIZE + 4}"):
        check_spec(spec, other, what="eval", reference="ck")


def test_convert_records_the_spec_and_old_manifests_still_read(
    demo_root: Path, demo_convert: Path, tmp_path
) -> None:
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(demo_root, demo_convert))
    corpus = Corpus.open(demo_convert)
    assert corpus.spec == ObservationSpec.from_settings(cfg.sim, cfg.resolutions, None, cfg.prompt)
    assert corpus.spec.backend == "mesh" and corpus.spec.render == "full"
    assert "observation spec" in (demo_convert / "README.md").read_text()
    old = tmp_path / "v1"
    shutil.copytree(demo_convert, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["observation_spec"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    assert Corpus.open(old).spec == corpus.spec


def _cell_texts(text: str) -> list[str]:
    """The compact prompt's cells, in order (``t0 4x4: a, b | c, d`` lines)."""
    cells = []
    for line in text.splitlines():
        if re.match(r"^t-?\d+ \d+x\d+: ", line):
            cells += [c for row in line.split(": ", 1)[1].split(" | ") for c in row.split(", ")]
    return cells


def _grid_cells(frames: list, cfg: PromptConfig) -> list[tuple]:
    """What each cell of a compact prompt shows, from the grids (newest block first, row-major)."""
    out = []
    for frame in reversed(frames):
        (g,) = frame.values()
        for d, s, c in zip(g.depth.ravel(), g.semantic.ravel(), g.color.ravel(), strict=True):
            out.append((f"{d:.1f}", s if cfg.semantic else None, c if cfg.color else None))
    return out


def test_augmented_noise_reaches_the_training_text(demo_convert: Path, tmp_path: Path) -> None:
    """A noisy row's training text (re-rendered in another layout) differs from its source's exactly in
    the cells its recorded noise changed; the same seed gives the same text."""
    from solnav.train.data import PromptDataset, load_samples

    out = tmp_path / "aug"
    sets = [f'augment.input="{demo_convert}"', f'augment.out="{out}"']
    acfg = load_stage_config(DEMO_MANIFEST, "augment", AugmentConfig, sets)
    augment(acfg, progress=False)
    corpus = Corpus.open(out)
    assert corpus.spec is not None and corpus.spec.noise == acfg.noise
    assert corpus.spec.prompt == Corpus.open(demo_convert).prompt_config
    cfg = TRAINED_PROMPT
    assert not corpus.stored_matches(cfg)
    store = corpus.frames(cfg.resolutions(), ["train"])
    ds = load_samples([corpus], "train")
    data = PromptDataset(ds, None, corpora=[corpus], prompt=cfg, stores=[store])
    again = PromptDataset(ds, None, corpora=[corpus], prompt=cfg, stores=[corpus.frames(cfg.resolutions())])
    index = {sid: i for i, sid in enumerate(ds["sample_id"])}
    noisy = [i for i, n in enumerate(ds["noise"]) if n != "{}"][:40]
    assert noisy
    changed = 0
    for i in noisy:
        row = ds[i]
        source = index[row["sample_id"].split("#")[0]]
        clean = shown_frames([store.frame(row["frames_key"], s) for s in frame_steps(row["step"], cfg)], cfg)
        drawn = apply_noise(clean, NoiseConfig(**json.loads(row["noise"])), row["noise_seed"])
        text, source_text = data.text(i), data.text(source)
        assert text == again.text(i) == render_prompt(drawn, row["instruction"], cfg)
        assert source_text == render_prompt(clean, ds[source]["instruction"], cfg)
        noised = [a != b for a, b in zip(_grid_cells(drawn, cfg), _grid_cells(clean, cfg), strict=True)]
        differs = [a != b for a, b in zip(_cell_texts(text), _cell_texts(source_text), strict=True)]
        assert differs == noised
        changed += sum(noised)
    assert changed > 0


def _eval_args(demo_root: Path, demo_convert: Path, out: Path, checkpoint: Path, *extra: str) -> list[str]:
    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{out}"',
        f'eval.checkpoint="{checkpoint}"',
        f'eval.offline="{demo_convert}"',
        'eval.policies=["checkpoint"]',
        "eval.limit=1",
        "eval.max_steps=4",
        "eval.maps=0",
        "eval.offline_limit=8",
        *extra,
    ]
    return ["run", "eval", str(DEMO_MANIFEST), "--json"] + [x for s in sets for x in ("--set", s)]


def test_eval_refuses_a_differing_setting_and_records_an_allowed_one(
    demo_root: Path, demo_convert: Path, demo_checkpoint: Path, tmp_path: Path
) -> None:
    args = _eval_args(
        demo_root, demo_convert, tmp_path / "e", demo_checkpoint, "eval.sim.actions.turn_deg=30"
    )
    bad = CliRunner().invoke(app, args)
    assert bad.exit_code == 2
    (line,) = [x for x in bad.output.splitlines() if "error" in x]
    assert line.startswith("error: eval.sim.actions.turn_deg: eval has 30.0") and "has 15.0" in line
    assert not (tmp_path / "e" / "checkpoint").exists()
    ok = CliRunner().invoke(app, [*args, "--set", "eval.allow_spec_mismatch=['actions.turn_deg']"])
    assert ok.exit_code == 0, ok.output
    summary = json.loads((tmp_path / "e" / "summary.json").read_text())
    mismatch = {"key": "actions.turn_deg", f"checkpoint {demo_checkpoint}": 15.0, "eval": 30.0}
    assert summary["spec_mismatches"] == [mismatch]
    assert summary["policies"]["checkpoint"]["spec_mismatches"] == [mismatch]


def _tamper(corpus: Path, dest: Path, key: str, value: object) -> Path:
    shutil.copytree(corpus, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    section, field = key.split(".")
    manifest["observation_spec"][section][field] = value
    (dest / "manifest.json").write_text(json.dumps(manifest))
    return dest


def test_predict_scores_a_split_and_refuses_another_spec(
    demo_convert: Path, demo_checkpoint: Path, tmp_path: Path
) -> None:
    run = CliRunner().invoke
    ok = run(
        app,
        [
            "predict",
            str(demo_checkpoint),
            str(demo_convert),
            "--split",
            "val_seen",
            "--limit",
            "24",
            "--json",
        ],
    )
    assert ok.exit_code == 0, ok.output
    doc = json.loads(ok.stdout)
    assert doc["samples"] == 24 and 0.0 <= doc["step0_accuracy"] <= 1.0
    assert 0.0 <= doc["majority_baseline"]["step0_accuracy"] <= 1.0 and doc["spec_mismatches_allowed"] == []
    other_prompt = _tamper(demo_convert, tmp_path / "p", "prompt.style", "solnav_code")
    bad = run(
        app, ["predict", str(demo_checkpoint), str(other_prompt), "--split", "val_seen", "--limit", "8"]
    )
    assert bad.exit_code == 2 and "prompt.style" in bad.output and "solnav_code" in bad.output
    allowed = run(
        app,
        ["predict", str(demo_checkpoint), str(other_prompt), "--split", "val_seen", "--limit", "8", "--json",
         "--allow-mismatch", "prompt"],
    )  # fmt: skip
    assert allowed.exit_code == 0, allowed.output
    assert json.loads(allowed.stdout)["spec_mismatches_allowed"][0]["key"].startswith("prompt.")
    other_sensor = _tamper(demo_convert, tmp_path / "s", "camera.hfov_deg", 79.0)
    bad = run(app, ["predict", str(demo_checkpoint), str(other_sensor), "--split", "val_seen"])
    assert bad.exit_code == 2 and "camera.hfov_deg" in bad.output and "79.0" in bad.output


def _readme_snippet() -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(r"<!-- policy-snippet -->\n```python\n(.*?)```", text, re.S)
    assert m, "README lost its policy snippet"
    return m.group(1)


def test_checkpoint_is_portable_and_not_shadowed(
    demo_convert: Path, demo_checkpoint: Path, tmp_path: Path
) -> None:
    """The README snippet runs in a fresh process from a directory holding its own train.py, eval.py,
    pipeline.py and eval/ package, and gives the same logits as this process."""
    from peft import PeftConfig

    from solnav import Policy

    adapter = PeftConfig.from_pretrained(str(demo_checkpoint))
    info = json.loads((demo_checkpoint / "train_config.json").read_text())
    assert adapter.base_model_name_or_path == info["base_model"]["local_path"] is not None
    assert info["id2label"] == {"0": "stop", "1": "turn_left", "2": "turn_right", "3": "move_forward"}
    card = (demo_checkpoint / "README.md").read_text()
    assert (
        "library_name: peft" in card and "selected on `val_seen`" in card and "observation spec key" in card
    )
    assert (demo_checkpoint / "observation_spec.json").is_file()

    user = tmp_path / "user"
    (user / "eval").mkdir(parents=True)
    for name in ("train.py", "eval.py", "pipeline.py", "eval/__init__.py"):
        (user / name).write_text(
            "raise SystemExit('the user module was imported')\n" if "eval" in name else "X = 1\n"
        )
    snippet = _readme_snippet().replace("out/demo/train", str(demo_checkpoint))
    snippet = snippet.replace("out/demo/convert", str(demo_convert)).replace('"val_unseen"', '"val_seen"')
    check = "import json, train\nassert train.X == 1  # the user's own train.py\n"
    check += "print(json.dumps(policy.logits(policy.prompts_for(corpus, rows)).tolist()))\n"
    script = snippet + "\n" + check
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=user, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    theirs = np.asarray(json.loads(done.stdout.strip().splitlines()[-1]), dtype=np.float32)
    policy = Policy.from_pretrained(demo_checkpoint)
    corpus = Corpus.open(demo_convert)
    rows = corpus.samples("val_seen", limit=theirs.shape[0])
    assert np.array_equal(policy.logits(policy.prompts_for(corpus, rows)), theirs)
    with pytest.raises(PipelineError, match="prompt 0 is in style 'paper', this policy reads 'compact'"):
        policy.predict([rows[0]["prompt"]])  # the corpus's stored paper prompt, not what the policy reads
    cli = subprocess.run(
        [str(Path(sys.executable).with_name("pipeline")), "--help"], cwd=user, capture_output=True, text=True
    )
    assert cli.returncode == 0 and "predict" in cli.stdout
