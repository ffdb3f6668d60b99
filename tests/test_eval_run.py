"""Closed-loop eval on the synthetic demo: harness check, convert equivalence, resume, bad inputs."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from solnav.eval import run as eval_run
from solnav.eval.agents import OracleAgent
from solnav.eval.loop import run_episode
from solnav.eval.run import EvalConfig
from solnav.pipeline.config import load_manifest, load_stage_config
from solnav.pipeline.episodes import read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.shards import read_rows, shard_files

from conftest import DEMO_MANIFEST, demo_overrides

DEMO_SPLIT = "val_unseen"


def eval_cfg(demo_root: Path, out: Path, *overrides: str, episodes: Path | None = None) -> EvalConfig:
    ds = episodes or demo_root / "datasets" / "R2R_VLNCE_synthetic"
    sets = [
        f'eval.episodes="{ds}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{out}"',
        'eval.policies=["oracle", "random", "forward"]',
        "eval.maps=1",
    ]
    # The demo's [eval] table as shipped, minus the checkpoint (trained elsewhere) and offline scoring.
    doc = load_manifest(DEMO_MANIFEST)
    doc["eval"].pop("offline", None)
    doc["eval"].pop("checkpoint", None)
    return load_stage_config(doc, "eval", EvalConfig, sets + list(overrides))


@pytest.fixture(scope="module")
def baseline_eval(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("eval")
    return eval_run.run(eval_cfg(demo_root, out), progress=False)


@pytest.mark.slow
def test_oracle_is_near_perfect_and_baselines_are_not(baseline_eval: dict[str, Any]) -> None:
    pol = baseline_eval["policies"]
    oracle = pol["oracle"]["metrics"]
    assert oracle["episodes"] >= 3
    assert oracle["success"] >= 0.95 and oracle["spl"] >= 0.9
    assert oracle["ndtw"] >= 0.9
    for name in ("random", "forward"):
        assert pol[name]["metrics"]["success"] <= oracle["success"] - 0.3, name
    assert "| oracle |" in baseline_eval["table"] and "| random |" in baseline_eval["table"]


@pytest.mark.slow
def test_outputs_rows_predictions_and_map(baseline_eval: dict[str, Any]) -> None:
    out = Path(baseline_eval["out"])
    assert (out / "metrics.md").read_text().count("|") > 10
    rows = pq.read_table(out / "oracle" / "episodes.parquet").to_pylist()
    n = baseline_eval["policies"]["oracle"]["metrics"]["episodes"]
    assert len(rows) == n and all(r["stop_called"] for r in rows)
    preds = json.loads((out / "oracle" / "predictions_r2r.json").read_text())
    assert set(preds) == {r["episode_id"] for r in rows}
    first = preds[rows[0]["episode_id"]]
    assert set(first[0]) == {"position", "heading", "stop"}
    assert first[-1]["stop"] and not any(p["stop"] for p in first[:-1])
    assert len(first) == rows[0]["steps"] + 1
    maps = sorted((out / "oracle" / "maps").glob("*.png"))
    assert len(maps) == 1 and maps[0].stat().st_size > 5000


@pytest.mark.slow
def test_strategies_agree_for_the_oracle(
    demo_root: Path, tmp_path: Path, baseline_eval: dict[str, Any]
) -> None:
    """chunk and chain execute exactly the gt sequence for the oracle, like first does."""
    ref = baseline_eval["policies"]["oracle"]["metrics"]
    for strategy in ("chunk", "chain"):
        cfg = eval_cfg(
            demo_root, tmp_path / strategy, f'eval.strategy="{strategy}"', 'eval.policies=["oracle"]'
        )
        got = eval_run.run(cfg, progress=False)["policies"]["oracle"]["metrics"]
        assert got == ref, strategy


@pytest.mark.slow
def test_eval_and_convert_give_identical_grids_and_prompts(demo_root: Path, demo_convert: Path) -> None:
    """convert's samples for an episode vs eval's oracle replay of it, step by step."""
    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import resolve_sim
    from solnav.stages.convert import ConvertConfig

    ccfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(demo_root, demo_convert))
    split = ccfg.splits[-1]
    eps = read_split("r2r", ccfg.episodes, split, ccfg.scenes).episodes
    ep = eps[0]
    samples = [r for f in shard_files(demo_convert, "samples", split) for r in read_rows(f)]
    mine = sorted((r for r in samples if r["episode_id"] == ep.episode_id), key=lambda r: r["step"])
    frames = [r for f in shard_files(demo_convert, "frames", split) for r in read_rows(f)]
    key = mine[0]["frames_key"]
    frows = {r["step"]: r for r in frames if r["frames_key"] == key}
    sim = make_simulator(resolve_sim(ccfg.sim))
    try:
        sim.open_scene(ep.scene_path)
        trace = run_episode(sim, ep, OracleAgent(), ccfg.prompt, resolutions=ccfg.resolutions, record=True)
    finally:
        sim.close()
    assert len(trace.prompts) == len(mine) == len(ep.gt_actions)
    for t, row in enumerate(mine):
        assert trace.prompts[t] == row["prompt"], f"step {t}"
        for n in ccfg.resolutions:
            g = trace.frames[t][n]
            assert g.depth.ravel().tolist() == frows[t][f"depth_{n}"], (t, n)
            assert g.semantic.ravel().tolist() == frows[t][f"semantic_{n}"], (t, n)
            assert g.color.ravel().tolist() == frows[t][f"color_{n}"], (t, n)


@pytest.mark.slow
def test_killed_eval_resumes_with_the_same_summary(
    demo_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, baseline_eval: dict[str, Any]
) -> None:
    cfg = eval_cfg(demo_root, tmp_path / "e", 'eval.policies=["random"]')
    from solnav.eval.worker import evaluate_episode as real

    calls = {"n": 0}

    def dies_on_third(task: Any, tick: Any = None) -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # the user's Ctrl-C, mid-run
        return real(task, tick)

    monkeypatch.setattr(eval_run.PolicyEval, "unit_fn", dies_on_third)
    with pytest.raises(KeyboardInterrupt):
        eval_run.run(cfg, progress=False)
    assert len(list((tmp_path / "e" / "random" / "episodes").glob("*.json"))) == 2
    monkeypatch.setattr(eval_run.PolicyEval, "unit_fn", real)
    resumed = eval_run.run(cfg, progress=False)["policies"]["random"]
    assert resumed["episodes_resumed"] == 2
    assert resumed["metrics"] == baseline_eval["policies"]["random"]["metrics"]
    fresh = json.loads((Path(baseline_eval["out"]) / "random" / "summary.json").read_text())
    again = json.loads((tmp_path / "e" / "random" / "summary.json").read_text())
    assert again == fresh
    # A third run does no work.
    assert (
        eval_run.run(cfg, progress=False)["policies"]["random"]["episodes_resumed"]
        == resumed["metrics"]["episodes"]
    )
    # Another config in the same out dir is refused rather than mixed in.
    with pytest.raises(PipelineError, match="outputs never mix"):
        eval_run.run(
            eval_cfg(demo_root, tmp_path / "e", 'eval.policies=["random"]', "eval.seed=5"), progress=False
        )


def _strip_split(src: Path, dst: Path, split: str) -> None:
    """A test-style split: no goals, no reference path, no gt file."""
    (dst / split).mkdir(parents=True)
    with gzip.open(src / split / f"{split}.json.gz", "rt") as fh:
        doc = json.load(fh)
    for ep in doc["episodes"]:
        ep.pop("goals", None)
        ep.pop("reference_path", None)
    with gzip.open(dst / split / f"{split}.json.gz", "wt") as fh:
        json.dump(doc, fh)


@pytest.mark.slow
def test_split_without_goals_writes_predictions_and_no_metrics(demo_root: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    _strip_split(demo_root / "datasets" / "R2R_VLNCE_synthetic", ds, DEMO_SPLIT)
    cfg = eval_cfg(
        demo_root, tmp_path / "e", 'eval.policies=["forward"]', "eval.forward_steps=3", episodes=ds
    )
    res = eval_run.run(cfg, progress=False)["policies"]["forward"]
    assert res["metrics"] is None and "no metrics" in res["note"]
    preds = json.loads((tmp_path / "e" / "forward" / "predictions_r2r.json").read_text())
    assert preds and all(len(v) == 5 and v[-1]["stop"] for v in preds.values())
    with pytest.raises(PipelineError, match="oracle.*does not exist"):
        eval_run.run(
            eval_cfg(demo_root, tmp_path / "o", 'eval.policies=["oracle"]', episodes=ds), progress=False
        )


@pytest.mark.slow
def test_missing_scene_is_a_recorded_skip(demo_root: Path, tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    shutil.copytree(demo_root / "scene_datasets", scenes)
    split = "train"  # the demo's val_unseen has a single house; train spans several
    eps = read_split("r2r", demo_root / "datasets" / "R2R_VLNCE_synthetic", split, scenes).episodes
    gone = eps[0].scene
    lost = [e for e in eps if e.scene == gone]
    assert 0 < len(lost) < len(eps)
    shutil.rmtree(eps[0].scene_path.parent)  # under the copy: read_split resolved it against `scenes`
    cfg = eval_cfg(
        demo_root,
        tmp_path / "e",
        'eval.policies=["oracle"]',
        f'eval.scenes="{scenes}"',
        f'eval.split="{split}"',
    )
    res = eval_run.run(cfg, progress=False)["policies"]["oracle"]
    assert res["skip_reasons"].get("unknown_scene") == len(lost)
    assert res["metrics"]["episodes"] == len(eps) - len(lost)
    listed = json.loads((tmp_path / "e" / "oracle" / "summary.json").read_text())["skipped_episodes"]
    assert len(listed) == len(lost) and all(gone in s["detail"] for s in listed)


def test_config_errors_name_the_key(demo_root: Path, tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match="eval.policies: unknown policy 'smart'"):
        eval_cfg(demo_root, tmp_path, 'eval.policies=["smart"]')
    with pytest.raises(PipelineError, match="eval.strategy"):
        eval_cfg(demo_root, tmp_path, 'eval.strategy="all"')
    with pytest.raises(PipelineError, match="eval.checkpoint: required"):
        eval_run.run(eval_cfg(demo_root, tmp_path / "c", 'eval.policies=["checkpoint"]'), progress=False)
    with pytest.raises(PipelineError, match="eval.episodes"):
        eval_run.run(eval_cfg(demo_root, tmp_path, episodes=tmp_path / "nope"), progress=False)
    assert isinstance(eval_cfg(demo_root, tmp_path, "eval.prompt.style='compact'").prompt, PromptConfig)


@pytest.mark.slow
def test_cli_runs_eval_from_the_manifest(demo_root: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from solnav.cli import app

    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{tmp_path / "e"}"',
        'eval.policies=["oracle", "forward"]',
        "eval.limit=2",
        "eval.maps=0",
    ]
    second = read_split(
        "r2r", demo_root / "datasets" / "R2R_VLNCE_synthetic", DEMO_SPLIT, demo_root / "scene_datasets"
    )
    wanted = second.episodes[1].episode_id
    sets.append(f'eval.map_episodes=["{wanted}"]')  # a map on request
    args = ["run", "eval", str(DEMO_MANIFEST), "--json"] + [x for s in sets for x in ("--set", s)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["policies"]["oracle"]["metrics"]["success"] == 1.0
    assert doc["policies"]["forward"]["metrics"]["episodes"] == 2
    assert [p.stem for p in (tmp_path / "e" / "forward" / "maps").glob("*.png")] == [wanted]
    bad = CliRunner().invoke(app, ["run", "eval", str(DEMO_MANIFEST), "--set", "eval.strategy=all"])
    assert bad.exit_code == 2 and "eval.strategy" in bad.output


@pytest.mark.slow
def test_offline_prompts_from_frames_equal_the_stored_ones(demo_convert: Path) -> None:
    from solnav.pipeline.corpus import Corpus
    from solnav.pipeline.policy.checkpoint import corpus_prompts, score_rows

    corpus = Corpus.open(demo_convert)
    cfg = PromptConfig()  # the demo manifest's convert prompt
    rows = score_rows(corpus, DEMO_SPLIT, limit=30)
    stored = corpus_prompts(corpus, rows, cfg, "stored")
    rendered = corpus_prompts(corpus, rows, cfg, "frames")
    assert len(stored) == 30
    assert rendered == stored
    other = PromptConfig(style="compact", history=False)
    with pytest.raises(PipelineError, match="field 'prompt'"):
        corpus_prompts(corpus, rows[:5], other, "stored")
    auto = corpus_prompts(corpus, rows[:5], other, "auto")
    assert auto[0].startswith("task: ")  # re-rendered in the checkpoint's layout


@pytest.mark.slow
def test_rxr_predictions_in_the_leaderboard_format(tmp_path: Path) -> None:
    from solnav.pipeline.demo.generate import generate

    root = tmp_path / "rxr"
    generate(root, scenes=3, episodes_per_scene=2, seed=1, fmt="rxr", progress=False)
    ds = root / "datasets" / "RxR_VLNCE_synthetic"
    # RxR-CE gt uses 30 degree turns: the rxr_ce preset replays it (SOL-Nav's 15 degrees need rederived gt).
    sets = ['eval.policies=["oracle"]', 'eval.dataset="rxr"', 'eval.sim.preset="rxr_ce"']
    cfg = eval_cfg(root, tmp_path / "e", *sets, episodes=ds)
    res = eval_run.run(cfg, progress=False)["policies"]["oracle"]
    assert res["metrics"]["success"] >= 0.95
    lines = [
        json.loads(x) for x in (tmp_path / "e" / "oracle" / "predictions_rxr.jsonl").read_text().splitlines()
    ]
    assert len(lines) == res["metrics"]["episodes"]
    ids = [x["instruction_id"] for x in lines]
    assert ids == sorted(ids) and all(isinstance(i, int) for i in ids)
    for x in lines:
        path = x["path"]
        assert all(a != b for a, b in zip(path, path[1:], strict=False))  # positions that changed only


@pytest.mark.slow
def test_process_pool_gives_the_inline_result(
    demo_root: Path, tmp_path: Path, baseline_eval: dict[str, Any]
) -> None:
    cfg = eval_cfg(demo_root, tmp_path / "e", 'eval.policies=["random"]', "eval.maps=0")
    res = eval_run.run(cfg, progress=False, jobs=2)["policies"]["random"]
    assert res["metrics"] == baseline_eval["policies"]["random"]["metrics"]


def test_strategies_query_the_policy_as_documented(demo_root: Path) -> None:
    from solnav.eval.agents import ForwardAgent
    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import SimConfig, resolve_sim

    cfg = eval_cfg(demo_root, demo_root / "unused")
    ep = read_split("r2r", cfg.episodes, DEMO_SPLIT, cfg.scenes).episodes[0]
    sim = make_simulator(resolve_sim(SimConfig()))  # eval.sim unset: the defaults (no checkpoint)
    sim.open_scene(ep.scene_path)
    try:
        got = {}
        for strategy in ("first", "chunk", "chain"):
            tr = run_episode(sim, ep, ForwardAgent(steps=7), PromptConfig(), strategy=strategy)
            got[strategy] = (tr.actions, tr.queries, tr.stop_called, len(tr.positions))
        capped = run_episode(sim, ep, ForwardAgent(steps=50), PromptConfig(), max_steps=5)
    finally:
        sim.close()
    assert got["first"] == ([3] * 7 + [0], 8, True, 9)
    assert got["chunk"] == ([3] * 7 + [0], 2, True, 9)  # chunks predicted at steps 0 and 4
    assert got["chain"] == got["first"]
    assert capped.actions == [3] * 5 and not capped.stop_called  # a timeout, not a STOP


@pytest.mark.slow
def test_previous_actions_agree_between_eval_train_and_offline(demo_root: Path, demo_convert: Path) -> None:
    """The demo's train prompt (previous actions shown): eval's closed-loop replay, train's rendering
    from the frames shards and offline eval's rendering give the same text at every step."""
    from solnav.pipeline.corpus import Corpus
    from solnav.pipeline.policy.checkpoint import corpus_prompts, score_rows
    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import resolve_sim
    from solnav.stages.convert import ConvertConfig
    from solnav.train.data import PromptDataset
    from solnav.train.data import load_samples as train_samples
    from solnav.train.run import TrainConfig

    ccfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(demo_root, demo_convert))
    pcfg = load_stage_config(DEMO_MANIFEST, "train", TrainConfig).prompt
    assert pcfg is not None and pcfg.prev_actions == 3
    split = ccfg.splits[-1]
    ep = read_split("r2r", ccfg.episodes, split, ccfg.scenes).episodes[0]
    sim = make_simulator(resolve_sim(ccfg.sim))
    try:
        sim.open_scene(ep.scene_path)
        trace = run_episode(sim, ep, OracleAgent(), pcfg, resolutions=ccfg.resolutions, record=True)
    finally:
        sim.close()
    corpus = Corpus.open(demo_convert)
    ds = train_samples([corpus], split)
    rows = [i for i, sid in enumerate(ds["sample_id"]) if sid.startswith(f"{split}/{ep.episode_id}/")]
    frames = corpus.frames(pcfg.resolutions(), [split])
    train = PromptDataset(ds, None, corpora=[corpus], prompt=pcfg, stores=[frames])
    texts = {int(ds[i]["step"]): train.text(i) for i in rows}
    assert len(texts) == len(trace.prompts) and "previous actions: none, none, none" in texts[0]
    assert [texts[t] for t in range(len(texts))] == trace.prompts
    scored = score_rows(corpus, split, limit=len(rows) + 200)
    offline = corpus_prompts(corpus, scored, pcfg, "frames")
    by_id = dict(zip([r["sample_id"] for r in scored], offline, strict=True))
    shared = [i for i in rows if ds[i]["sample_id"] in by_id]
    assert shared
    for i in shared:
        assert by_id[ds[i]["sample_id"]] == texts[int(ds[i]["step"])]


def test_the_summary_says_what_each_policy_does(demo_root: Path, tmp_path: Path) -> None:
    """The stop baseline, behaviour counts per policy, the overview figure and the max_steps warning."""
    from solnav.eval.behaviour import longest_run

    cfg = eval_cfg(demo_root, tmp_path / "e", 'eval.policies=["oracle", "stop", "forward"]', "eval.limit=3")
    res = eval_run.run(cfg, progress=False)
    stop, oracle = res["policies"]["stop"], res["policies"]["oracle"]
    b = stop["behaviour"]
    assert b["stop_rate"] == 1.0 and b["path_length_zero"] == 3 and b["actions"]["stop"] == 3
    assert b["timeouts"] == 0 and b["timeout_mean_steps"] is None and b["long_runs"] == 0
    assert stop["metrics"]["steps"] == 1.0 and stop["metrics"]["path_length"] == 0.0
    assert oracle["behaviour"]["stop_rate"] == 1.0 and oracle["behaviour"]["path_length_zero"] == 0
    assert sum(oracle["behaviour"]["action_share"].values()) == pytest.approx(1.0, abs=1e-3)
    assert "| stop | 100% | 3 | 0 |" in res["table"] and res["warnings"] == []
    assert (tmp_path / "e" / "overview.png").stat().st_size > 5_000
    assert longest_run([1, 1, 1, 3, 3, 1]) == 3 and longest_run([]) == 0
    capped = eval_cfg(
        demo_root, tmp_path / "c", 'eval.policies=["oracle"]', "eval.limit=2", "eval.max_steps=20"
    )
    res = eval_run.run(capped, progress=False)
    (warning,) = res["warnings"]
    assert warning.startswith("eval.max_steps=20 is below the longest gt path of split 'val_unseen'")
    assert res["policies"]["oracle"]["warnings"] == [warning]
    assert res["policies"]["oracle"]["behaviour"]["timeouts"] == 2


def test_episodes_that_selected_the_checkpoint_are_left_out(demo_root: Path, tmp_path: Path) -> None:
    """train.selection's held-out episodes of the eval split picked the checkpoint: every policy's
    numbers leave them out by default (optimistic otherwise), and ``include`` keeps them with a warning."""
    eps = read_split(
        "r2r", demo_root / "datasets" / "R2R_VLNCE_synthetic", DEMO_SPLIT, demo_root / "scene_datasets"
    ).episodes
    held = [eps[0].episode_id, eps[1].episode_id]
    ckpt = tmp_path / "train"
    ckpt.mkdir()
    selection = {"split": DEMO_SPLIT, "holdout": 0.25, "held_out_episodes": held}
    (ckpt / "metrics.json").write_text(json.dumps({"selection": selection}))
    sets = ['eval.policies=["stop"]', f'eval.checkpoint="{ckpt}"', "eval.maps=0"]
    res = eval_run.run(eval_cfg(demo_root, tmp_path / "e", *sets), progress=False)
    stop = res["policies"]["stop"]
    assert stop["metrics"]["episodes"] == len(eps) - 2 and stop["selection_excluded"] == 2
    assert res["selection_excluded"] == sorted(held) and not res["warnings"]
    cfg = eval_cfg(demo_root, tmp_path / "i", *sets, 'eval.selection_episodes="include"')
    res = eval_run.run(cfg, progress=False)
    assert res["policies"]["stop"]["metrics"]["episodes"] == len(eps)
    assert any("selected on 2 held-out episodes" in w for w in res["warnings"])
    selection.update(split="val_seen")
    (ckpt / "metrics.json").write_text(json.dumps({"selection": selection}))
    assert eval_run.selection_holdout(eval_cfg(demo_root, tmp_path / "x", *sets)) == (set(), [])
    (ckpt / "metrics.json").write_text(json.dumps({"selection": {"split": DEMO_SPLIT, "holdout": 0}}))
    held_none, warnings = eval_run.selection_holdout(eval_cfg(demo_root, tmp_path / "x", *sets))
    assert held_none == set() and "all of split" in warnings[0]
