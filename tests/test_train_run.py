"""The train stage end to end on a tiny random BERT: outputs, predictor, resume, reruns, bad inputs, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file
from typer.testing import CliRunner

from solnav.cli import app
from solnav.pipeline.config import load_stage_config
from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.policy.checkpoint import Policy
from solnav.pipeline.policy.metrics import chunk_metrics
from solnav.train.run import TrainConfig, run

from train_support import tiny_bert, write_corpus

FAST = dict(
    pooling="mean",
    head="mlp",
    max_length=128,
    batch_size=4,
    eval_batch_size=8,
    learning_rate=1e-3,
    logging_steps=2,
    eval_splits=["val_seen"],
)


@pytest.fixture(scope="module")
def bert(tmp_path_factory):
    return tiny_bert(tmp_path_factory.mktemp("bert"))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory, bert, corpus):
    out = tmp_path_factory.mktemp("train") / "out"
    cfg = TrainConfig(data=[corpus], out=out, model=str(bert), epochs=2, eval_steps=5, **FAST)
    return cfg, run(cfg, progress=False)


def test_outputs_and_metrics(trained):
    cfg, summary = trained
    out = Path(cfg.out)
    for name in ("adapter_model.safetensors", "adapter_config.json", "train_config.json", "label_map.json"):
        assert (out / name).is_file(), name
    assert (out / "tokenizer" / "tokenizer_config.json").is_file()
    assert (out / "curves.png").stat().st_size > 1000
    metrics = json.loads((out / "metrics.json").read_text())
    val = metrics["splits"]["val_seen"]
    for key in (
        "step0_accuracy",
        "step3_accuracy",
        "chunk_exact_match",
        "per_class_step0",
        "confusion_step0",
    ):
        assert key in val
    assert np.asarray(val["confusion_all_steps"]).sum() == 4 * val["samples"]
    assert val["majority_baseline"]["step0_accuracy"] == summary["val_majority_step0_accuracy"]
    assert summary["steps"] == 20 and summary["prompt_source"] == "stored"
    assert summary["train_samples_per_second"] > 0
    assert json.loads((out / "label_map.json").read_text()) == {
        "0": "stop",
        "1": "turn_left",
        "2": "turn_right",
        "3": "move_forward",
    }
    assert (
        len(metrics["class_weights"]) == 4
        and sum(metrics["train_label_counts"]) == 4 * summary["train_samples"]
    )
    # an adapter saved with the heads: they are in the file, next to the LoRA matrices
    keys = load_file(str(out / "adapter_model.safetensors")).keys()
    assert any("heads" in k for k in keys) and any("lora_A" in k for k in keys)


def test_predictor_reproduces_the_reported_metrics(trained, corpus):
    cfg, _ = trained
    from solnav.train.data import labels_of, load_samples

    pred = Policy.from_pretrained(cfg.out)
    assert pred.prompt_config.style == "compact" and pred.prompt_config.history is False
    ds = load_samples([Corpus.open(corpus)], "val_seen")
    chunks, probs = pred.predict(list(ds["prompt"]))
    assert chunks.dtype == np.int64 and chunks.shape == (len(ds), 4)
    assert probs.dtype == np.float32 and probs.shape == (len(ds), 4, 4)
    assert np.allclose(probs.sum(-1), 1.0, atol=1e-5) and np.array_equal(probs.argmax(-1), chunks)
    reported = json.loads((Path(cfg.out) / "metrics.json").read_text())["splits"]["val_seen"]
    again = chunk_metrics(chunks, labels_of(ds), [3, 3, 3, 0])
    assert again["confusion_all_steps"] == reported["confusion_all_steps"]
    # a second load gives the same numbers bit for bit
    assert np.array_equal(
        Policy.from_pretrained(cfg.out).logits(list(ds["prompt"])[:5]), pred.logits(list(ds["prompt"])[:5])
    )


def test_rerun_does_no_work_and_another_config_is_refused(trained):
    cfg, summary = trained
    again = run(cfg, progress=False)
    assert again["skipped"] and again["val_step0_accuracy"] == summary["val_step0_accuracy"]
    other = TrainConfig(**{**cfg.__dict__, "learning_rate": 5e-4})
    with pytest.raises(PipelineError, match="holds a train run with config hash"):
        run(other, progress=False)


class Crash(Exception):
    pass


def test_resume_from_a_mid_run_checkpoint_continues_the_same_schedule(tmp_path, bert, corpus):
    from transformers import TrainerCallback

    class CrashAfterSave(TrainerCallback):
        def on_save(self, args, state, control, **kwargs):
            if state.global_step == 4:
                raise Crash("simulated crash after the step-4 checkpoint")

    common = dict(data=[corpus], model=str(bert), max_steps=8, eval_steps=4, **FAST)
    whole = TrainConfig(out=tmp_path / "whole", **common)
    run(whole, progress=False)
    broken = TrainConfig(out=tmp_path / "broken", **common)
    with pytest.raises(Crash):
        run(broken, progress=False, callbacks=[CrashAfterSave()])
    assert (tmp_path / "broken" / "checkpoints" / "checkpoint-4").is_dir()
    assert not (tmp_path / "broken" / "metrics.json").exists()
    run(broken, progress=False)
    a = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    b = json.loads((tmp_path / "broken" / "metrics.json").read_text())

    def logged(m):
        return [(e["step"], e["loss"], e["learning_rate"]) for e in m["log_history"] if "loss" in e]

    assert [e[0] for e in logged(b)] == [e[0] for e in logged(a)] == [2, 4, 6, 8]
    # after the crash: the same learning rates and the same losses, as if nothing had happened
    assert [e for e in logged(b) if e[0] > 4] == [e for e in logged(a) if e[0] > 4]
    wa = load_file(str(tmp_path / "whole" / "checkpoints" / "checkpoint-8" / "adapter_model.safetensors"))
    wb = load_file(str(tmp_path / "broken" / "checkpoints" / "checkpoint-8" / "adapter_model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert np.array_equal(wa[k].numpy(), wb[k].numpy()), k


def test_bad_model_path_fails_before_training(tmp_path, corpus):
    cfg = TrainConfig(data=[corpus], out=tmp_path / "o", model=str(tmp_path / "missing-model"), **FAST)
    with pytest.raises(PipelineError, match="does not exist"):
        run(cfg, progress=False)
    assert not (tmp_path / "o" / "checkpoints").exists()


def test_bad_inputs_fail_before_training(tmp_path, bert, corpus):
    from solnav.pipeline.obs.prompt import PromptConfig

    cases = [
        ({"prompt": PromptConfig(style="paper", current=8)}, r"needs 8x8 grids"),
        ({"eval_splits": ["val_unseen"]}, r"split 'val_unseen' is empty"),
        ({"data": [tmp_path / "nowhere"]}, r"is not a directory"),
        ({"max_length": 16}, r"without any history .* more than train.max_length=16"),
    ]
    for i, (change, message) in enumerate(cases):
        cfg = TrainConfig(**{**dict(data=[corpus], out=tmp_path / str(i), model=str(bert), **FAST), **change})
        with pytest.raises(PipelineError, match=message):
            run(cfg, progress=False)
        assert not (tmp_path / str(i) / "checkpoints").exists()


def test_cli_runs_train_with_set_overrides(tmp_path, bert, corpus):
    manifest = tmp_path / "job.toml"
    manifest.write_text(
        "[train]\n"
        f'data = ["{corpus}"]\n'
        f'out = "{tmp_path / "cli"}"\n'
        f'model = "{bert}"\n'
        'pooling = "cls"\nhead = "linear"\nmax_length = 128\neval_splits = ["val_seen"]\n'
    )
    result = CliRunner().invoke(
        app,
        [
            "run",
            "train",
            str(manifest),
            "--set",
            "train.max_steps=3",
            "--set",
            "train.eval_steps=3",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["steps"] == 3 and summary["best_checkpoint"].endswith("checkpoint-3")
    bad = CliRunner().invoke(app, ["run", "train", str(manifest), "--set", "train.pooling=max"])
    assert bad.exit_code == 2 and "train.pooling" in bad.output
    cfg = load_stage_config(manifest, "train", TrainConfig, ["train.lora.r=4"])
    assert cfg.lora.r == 4 and cfg.lora.alpha == 32


def test_head_learning_rate_puts_the_heads_in_their_own_group(tmp_path, bert, corpus):
    from solnav.pipeline.policy.model import build_policy
    from solnav.train.trainer import head_lr_optimizer

    model = build_policy(str(bert), pooling="mean", head="mlp")
    same = TrainConfig(data=[corpus], out=tmp_path / "a", model=str(bert), **FAST)
    assert head_lr_optimizer(model, same) is None
    cfg = TrainConfig(
        data=[corpus], out=tmp_path / "b", model=str(bert), **{**FAST, "head_learning_rate": 5e-2}
    )
    opt = head_lr_optimizer(model, cfg)
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    lora, heads = opt.param_groups
    assert (lora["lr"], heads["lr"]) == (1e-3, 5e-2)
    assert {id(p) for g in (lora, heads) for p in g["params"]} == trainable
    head_ids = {id(p) for n, p in model.named_parameters() if p.requires_grad and ".heads." in n}
    assert {id(p) for p in heads["params"]} == head_ids and lora["params"]
    with pytest.raises(PipelineError, match="head_learning_rate"):
        TrainConfig(data=[corpus], out=tmp_path / "c", head_learning_rate=-1.0)
