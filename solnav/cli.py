"""The ``pipeline`` command. Commands import their stage lazily so ``--help`` and a conversion-only
install never load torch or Ray."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from importlib import import_module
from pathlib import Path
from typing import Any

import typer
from typer.core import TyperGroup

from solnav.pipeline.errors import PipelineError, naming
from solnav.pipeline.obs.actions import CHUNK_SIZE
from solnav.pipeline.obs.prompt import prompt_styles

_CLICK = sys.modules[typer.BadParameter.__module__]
"""The exceptions of the click that typer parses with (typer >= 0.2x vendors its own copy)."""


class _OneLineErrors(TyperGroup):
    """The root command. A usage error (``-j abc``, a missing argument, an unknown option) is reported
    like every other refusal: one unwrapped ``error:`` line on stderr and exit 2, not a usage box."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except _CLICK.ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help is already printed
                sys.exit(exc.exit_code)
            sys.stderr.write("error: " + " ".join(exc.format_message().split()) + "\n")
            sys.exit(2 if isinstance(exc, _CLICK.UsageError) else exc.exit_code)
        except (_CLICK.Abort, typer.Abort):
            sys.stderr.write("error: aborted\n")
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_OneLineErrors, help="SOL-Nav structured observation language pipeline.", no_args_is_help=True
)
run_app = typer.Typer(
    help="Run a stage of a job manifest: convert, augment, train, eval, dagger.", no_args_is_help=True
)
bench_app = typer.Typer(
    help="Benchmarks: ratios against straightforward references, same run.", no_args_is_help=True
)
app.add_typer(run_app, name="run")
app.add_typer(bench_app, name="bench")


# stage -> (module, config class, run function). Each run(cfg, **options) returns a JSON-able summary.
STAGE_ENTRY = {
    "convert": ("solnav.stages.convert", "ConvertConfig", "run"),
    "augment": ("solnav.stages.augment", "AugmentConfig", "run"),
    "train": ("solnav.train.run", "TrainConfig", "run"),
    "eval": ("solnav.eval.run", "EvalConfig", "run"),
    "dagger": ("solnav.stages.dagger", "DaggerConfig", "run"),
}

SET_EXAMPLES = {
    "convert": "convert.shards=8",
    "augment": "augment.noise_copies=2",
    "train": "train.epochs=3",
    "eval": "eval.limit=20",
    "dagger": "dagger.p=0.5",
}


def set_help(stage: str) -> str:
    """The ``--set`` help of one stage, with an example of its own table."""
    return (
        f"Override a key of the \\[{stage}] table, e.g. --set {SET_EXAMPLES[stage]} (TOML value; repeatable)."
    )


def manifest_help(stage: str) -> str:
    """``[stage]`` escaped: rich markup would take it for a style tag and print nothing."""
    article = "an" if stage[0] in "aeiou" else "a"
    return f"Job manifest (TOML) with {article} \\[{stage}] table."


ACTIONS = ("gt", "rederive")


def _choice(option: str, value: str | None, choices: tuple[str, ...]) -> None:
    """An enumerated option, refused as the CLI's one-line error (exit 2) before anything is written; the
    parser's own choice errors would print a usage box instead."""
    if value is not None and value not in choices:
        raise PipelineError(f"{option}: expected one of {', '.join(choices)}, got {value!r}")


def _version(value: bool) -> None:
    if value:
        from solnav.pipeline.stage import package_version

        sys.stdout.write(f"solnav-pipeline {package_version()}\n")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
    verbose: int = typer.Option(0, "-v", "--verbose", count=True, help="More log output (debug)."),
    quiet: bool = typer.Option(False, "-q", "--quiet", help="Warnings and errors only."),
) -> None:
    """SOL-Nav structured observation language pipeline. Results go to stdout; progress and logs to
    stderr (and each output directory's _logs/)."""
    from solnav.pipeline.logs import configure
    from solnav.pipeline.report import console

    configure(-1 if quiet else verbose)
    console.quiet = quiet  # no resolved config or progress either


def _fail(exc: BaseException) -> None:
    """One line on stderr, never wrapped (logs and CI greps read it whole), and exit code 2."""
    sys.stderr.write("error: " + " ".join(_message(exc).splitlines()) + "\n")
    raise typer.Exit(2)


def _known_errors() -> tuple[type[BaseException], ...]:
    """Bad input and a failing environment, as opposed to bugs: the pipeline's own error, the operating
    system's (a file that is missing, unreadable, read-only, a directory that is a file) and the readers'
    of the formats the pipeline reads (Parquet / Arrow, JSON, zip, safetensors, text encodings)."""
    import zipfile

    import pyarrow as pa

    known: list[type[BaseException]] = [PipelineError, OSError, pa.ArrowException, json.JSONDecodeError]
    known += [zipfile.BadZipFile, UnicodeDecodeError]
    try:
        from safetensors import SafetensorError

        known.append(SafetensorError)
    except ImportError:  # a conversion-only install
        pass
    return tuple(known)


def _message(exc: BaseException) -> str:
    """The error as one line that names the file where the error knows it."""
    if isinstance(exc, PipelineError):
        return str(exc)
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


def _guard(fn: Callable[[], Any]) -> Any:
    """The CLI's one error boundary: known errors become one line and exit 2; anything else is a bug
    and keeps its traceback."""
    try:
        return fn()
    except _known_errors() as exc:
        _fail(exc)


def _emit(summary: Any, as_json: bool) -> None:
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2, default=str) + "\n")
        return
    from solnav.pipeline.report import print_summary

    print_summary(summary)


def _run_stage(stage: str, manifest: Path, overrides: list[str], as_json: bool, **options: Any) -> None:
    from solnav.pipeline.config import load_manifest, load_stage_config, to_dict
    from solnav.pipeline.stage import check_options

    mod_name, cls_name, fn_name = STAGE_ENTRY[stage]

    def go() -> Any:
        if "executor" in options:
            check_options(options["executor"], options["jobs"])
        doc = load_manifest(manifest)
        mod = import_module(mod_name)
        cfg = load_stage_config(doc, stage, getattr(mod, cls_name), overrides)
        if not as_json:
            from solnav.pipeline.report import print_config

            print_config(stage, to_dict(cfg))
        # What every reader and writer names itself; this names the output for an error that does not
        # (a full disk reported by a library without its file).
        with naming(cfg.out, f"write the {stage} output"):
            return getattr(mod, fn_name)(cfg, progress=not as_json, **options)

    result = _guard(go)
    if stage == "eval" and not as_json:
        _print_eval(result)
        return
    _emit(result, as_json)


def _print_eval(result: dict[str, Any]) -> None:
    """The eval summary as one table on stdout: a row per policy, its episodes and metrics."""
    from rich.table import Table

    from solnav.eval.metrics import metrics_rows
    from solnav.pipeline.report import out_console

    policies = result["policies"]
    head, rows = metrics_rows({p: s.get("metrics") or {} for p, s in policies.items()})
    sr = {p: ((s.get("metrics") or {}).get("ci95") or {}).get("success") for p, s in policies.items()}
    head = [*head, "SR 95% CI"]
    rows = [
        (n, [*c, "-" if sr[n] is None else f"{100 * sr[n][0]:.1f}-{100 * sr[n][1]:.1f}"]) for n, c in rows
    ]
    title = f"eval {result['split']}, strategy {result['strategy']}: {result['out']}"
    table = Table(title=title)
    for i, name in enumerate(["policy", *head, "evaluated", "skipped"]):
        table.add_column(name, justify="left" if i == 0 else "right")
    for (name, cells), s in zip(rows, policies.values(), strict=True):
        skipped = sum((s.get("skip_reasons") or {}).values())
        table.add_row(name, *cells, str(s.get("episodes_evaluated", "-")), str(skipped))
    out_console.print(table)
    if result.get("paired"):
        from solnav.eval.metrics import paired_table

        out_console.print("differences on the same episodes (95% CI), also in metrics.md:", markup=False)
        out_console.print(paired_table(result["paired"]), markup=False)
    if result.get("spec_mismatches"):
        out_console.print(f"observation spec keys allowed to differ: {', '.join(result['spec_mismatches'])}")


WAIT_HELP = "If another run holds the output directory, wait for it instead of stopping."


@run_app.command("convert")
def run_convert(
    manifest: Path = typer.Argument(..., help=manifest_help("convert")),
    set_: list[str] = typer.Option([], "--set", help=set_help("convert")),
    jobs: int = typer.Option(1, "-j", "--jobs", help="Worker processes (local executor)."),
    executor: str = typer.Option("local", "--executor", metavar="local|ray", help="Where tasks run."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address (default: start local)."),
    actions: str | None = typer.Option(
        None, "--actions", metavar="gt|rederive", help="Sets convert.actions."
    ),
    no_prompt: bool = typer.Option(False, "--no-prompt", help="Do not store prompt text in samples."),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """Replay episodes in a simulator and write frames/ + samples/ Parquet shards."""
    extra = list(set_)
    if actions is not None:
        _guard(lambda: _choice("--actions", actions, ACTIONS))
        extra.append(f"convert.actions={json.dumps(actions)}")
    if no_prompt:
        extra.append("convert.write_prompt=false")
    _run_stage("convert", manifest, extra, as_json, jobs=jobs, executor=executor, address=address, wait=wait)


@run_app.command("augment")
def run_augment(
    manifest: Path = typer.Argument(..., help=manifest_help("augment")),
    set_: list[str] = typer.Option([], "--set", help=set_help("augment")),
    noise_copies: int | None = typer.Option(None, "--noise-copies", help="Noisy copies per sample."),
    jobs: int = typer.Option(1, "-j", "--jobs", help="Worker processes (local executor)."),
    executor: str = typer.Option("local", "--executor", metavar="local|ray", help="Where tasks run."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address."),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """Paraphrase instructions with an LLM and add masking / replacement noise copies."""
    extra = list(set_)
    if noise_copies is not None:
        extra.append(f"augment.noise_copies={noise_copies}")
    _run_stage("augment", manifest, extra, as_json, jobs=jobs, executor=executor, address=address, wait=wait)


@run_app.command("train")
def run_train(
    manifest: Path = typer.Argument(..., help=manifest_help("train")),
    set_: list[str] = typer.Option([], "--set", help=set_help("train")),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """LoRA fine-tune an encoder with four action heads on samples shards."""
    _run_stage("train", manifest, list(set_), as_json, wait=wait)


@run_app.command("eval")
def run_eval(
    manifest: Path = typer.Argument(..., help=manifest_help("eval")),
    set_: list[str] = typer.Option([], "--set", help=set_help("eval")),
    jobs: int = typer.Option(1, "-j", "--jobs", help="Worker processes (local executor)."),
    executor: str = typer.Option("local", "--executor", metavar="local|ray", help="Where tasks run."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address."),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """Closed-loop evaluation: NE, SR, OS, SPL, PL, nDTW, SDTW."""
    _run_stage(
        "eval", manifest, list(set_), as_json, jobs=jobs, executor=executor, address=address, wait=wait
    )


@run_app.command("dagger")
def run_dagger(
    manifest: Path = typer.Argument(..., help=manifest_help("dagger")),
    set_: list[str] = typer.Option([], "--set", help=set_help("dagger")),
    jobs: int = typer.Option(1, "-j", "--jobs", help="Worker processes (local executor)."),
    executor: str = typer.Option("local", "--executor", metavar="local|ray", help="Where tasks run."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address."),
    wait: bool = typer.Option(False, "--wait", help=WAIT_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """Roll a checkpoint out mixed with the expert; write the visited states with the expert's labels."""
    _run_stage(
        "dagger", manifest, list(set_), as_json, jobs=jobs, executor=executor, address=address, wait=wait
    )


@app.command("rounds")
def rounds(
    manifest: Path = typer.Argument(..., help="Job manifest with [dagger], [train] and [eval] tables."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a key of any table, e.g. --set dagger.rounds=3 (TOML value; repeatable)."
    ),
    jobs: int = typer.Option(1, "-j", "--jobs", help="Worker processes for collection and eval."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON only."),
) -> None:
    """DAgger rounds: evaluate round 0, then per round collect, train on the union, evaluate."""
    from solnav.rounds import run_rounds

    result = _guard(lambda: run_rounds(manifest, list(set_), jobs=jobs, progress=not as_json))
    if as_json:
        _emit(result, True)
        return
    sys.stdout.write(result["table"])


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("data/demo"), "--out", help="Output root (scene_datasets/, datasets/)."),
    scenes: int = typer.Option(6, "--scenes", help="Number of synthetic houses."),
    episodes_per_scene: int = typer.Option(
        8, "--episodes-per-scene", help="Paths per house (up to 3 instructions each)."
    ),
    seed: int = typer.Option(0, "--seed"),
    fmt: str = typer.Option("r2r", "--format", metavar="r2r|rxr", help="Episode file format."),
    two_storey: int = typer.Option(
        0, "--two-storey", help="How many of the houses have two floors and a staircase (paths take it)."
    ),
    unseen_scenes: int = typer.Option(
        0, "--unseen-scenes", help="More houses whose paths are all val_unseen (no more training data)."
    ),
    val_seen_paths: int = typer.Option(
        0, "--val-seen-paths", help="More paths per seen house, all val_seen (no more training data)."
    ),
    mp3d_scale: int = typer.Option(
        0,
        "--mp3d-scale",
        help="How many of the houses (the last ones) are Matterport-scale: 2-3 floors, 18-27 rooms, "
        "0.6-1M triangles.",
    ),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Write synthetic MP3D-format houses and R2R-CE (or RxR-CE) format episodes."""
    from solnav.pipeline.demo.generate import generate

    _emit(
        _guard(
            lambda: generate(
                out,
                scenes,
                episodes_per_scene,
                seed,
                fmt,
                progress=not as_json,
                two_storey=two_storey,
                unseen_scenes=unseen_scenes,
                val_seen_paths=val_seen_paths,
                mp3d_scale=mp3d_scale,
            )
        ),
        as_json,
    )


@app.command("prompt")
def prompt(
    file: Path = typer.Argument(
        ...,
        help='JSON {"instruction": str, "frames": [{"6": {...}}, ...], "config"?: {...}, '
        '"actions"?: list of ids} (actions: those taken before the current step, for config.prev_actions)',
    ),
    style: str | None = typer.Option(
        None,
        "--style",
        metavar="|".join(prompt_styles()),
        help="Prompt style (default: the file's config.style, else paper).",
    ),
) -> None:
    """Print the prompt rendered from grid values in a JSON file (`pipeline inspect --json` writes one)."""
    from solnav.pipeline.obs.prompt import prompt_from_json

    def go() -> str:
        from solnav.pipeline.jsonio import read_json

        _choice("--style", style, prompt_styles())
        read_json(file, "prompt input")  # malformed or too deeply nested: named here, the one JSON rule
        return prompt_from_json(file, style)

    sys.stdout.write(_guard(go))


@app.command("inspect")
def inspect(
    out: Path = typer.Argument(..., help="A convert or augment output directory."),
    sample: str | None = typer.Option(None, "--sample", help="sample_id (default: the first episode's)."),
    step: int | None = typer.Option(
        None, "--step", help="Step of the sample's episode (default: the middle of the first episode)."
    ),
    png: Path | None = typer.Option(None, "--png", help="Draw the sample to this PNG."),
    json_out: Path | None = typer.Option(
        None, "--json", help="Write the sample in `pipeline prompt`'s input format to this file."
    ),
    scenes: Path | None = typer.Option(
        None, "--scenes", help="The convert job's scenes root: draw the re-rendered RGB and depth too."
    ),
) -> None:
    """Show one sample's prompt, export it as JSON, and draw it as a picture."""
    from solnav.inspect import inspect_sample

    text = _guard(lambda: inspect_sample(out, sample, png, step=step, json_out=json_out, scenes=scenes))
    sys.stdout.write(text)


@app.command("push")
def push(
    out: Path = typer.Argument(
        ..., help="A finished convert / augment output (dataset) or train output (model)."
    ),
    repo_id: str = typer.Argument(..., help="Hub repo id, e.g. user/solnav-r2r-ce."),
    private: bool = typer.Option(False, "--private", help="Create the repo private (if it does not exist)."),
    revision: str | None = typer.Option(None, "--revision", help="Branch to commit to (created if missing)."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="List what would be sent (path, bytes); send nothing."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
) -> None:
    """Publish a corpus or a checkpoint to the Hugging Face Hub, without _state/, logs, locks,
    temporaries, caches and intermediate checkpoints."""
    from solnav.push import push as fn

    summary = _guard(lambda: fn(out, repo_id, private=private, revision=revision, dry_run=dry_run))
    if as_json:
        _emit(summary, True)
        return
    from solnav.pipeline.report import print_push

    print_push(summary)


@app.command("predict")
def predict(
    checkpoint: Path = typer.Argument(..., help="A train output directory."),
    corpus: Path = typer.Argument(..., help="A convert or augment output directory."),
    split: str = typer.Option(..., "--split", help="The corpus split to score."),
    limit: int = typer.Option(0, "--limit", help="Score the first N samples (0: all)."),
    allow: list[str] = typer.Option(
        [], "--allow-mismatch", help="An observation spec key allowed to differ (repeatable; recorded)."
    ),
    batch_size: int = typer.Option(16, "--batch-size"),
    reads: bool = typer.Option(
        True,
        "--reads/--no-reads",
        help="Also score with each prompt part taken from another sample (what the policy reads).",
    ),
    reads_limit: int = typer.Option(400, "--reads-limit", help="Seeded samples for the reading report."),
    seed: int = typer.Option(0, "--seed", help="Seed of the reading report's samples and donors."),
    as_json: bool = typer.Option(False, "--json", help="Print the scores as JSON only."),
) -> None:
    """Teacher-forced scores of a checkpoint on a corpus split (step-0 and per-head accuracy, chunk
    exact match, the majority baseline), with the checkpoint's observation spec, and what it reads: the
    step-0 accuracy with each prompt part replaced by another sample's (the trajectories that selected
    the checkpoint left out)."""

    def score() -> dict[str, Any]:
        from solnav.pipeline.corpus import Corpus
        from solnav.pipeline.policy.checkpoint import Policy

        if limit < 0:
            raise PipelineError(f"--limit: expected >= 0, got {limit}")
        if batch_size < 1:
            raise PipelineError(f"--batch-size: expected >= 1, got {batch_size}")
        reader = Corpus.open(corpus)
        if split not in reader.splits:
            raise PipelineError(f"{corpus}: --split {split!r} is not among the corpus splits {reader.splits}")
        if reads_limit < 0:
            raise PipelineError(f"--reads-limit: expected >= 0, got {reads_limit}")
        policy = Policy.from_pretrained(checkpoint)
        report = policy.score(reader, split, limit=limit, batch_size=batch_size, allow=allow)
        if reads:
            report["reads"] = policy.reads(reader, split, limit=reads_limit, seed=seed, allow=allow)
        return report

    report = _guard(score)
    if as_json:
        _emit(report, True)
        return
    brief = {k: report[k] for k in ("split", "samples", "chunk_exact_match", "mean_step_accuracy")}
    brief.update({f"step{k}_accuracy": report[f"step{k}_accuracy"] for k in range(CHUNK_SIZE)})
    base = report.get("majority_baseline") or {}
    brief["majority_step0_accuracy"] = base.get("step0_accuracy")
    brief["majority_chunk_exact_match"] = base.get("chunk_exact_match")
    brief["spec_mismatches_allowed"] = report["spec_mismatches_allowed"]
    if "reads" in report:
        from solnav.pipeline.policy.reads import reading_table

        r = report["reads"]
        brief["reads_samples"] = r["samples"]
        brief["table"] = "what it reads:\n" + reading_table(r)
    _emit(brief, False)


@app.command("doctor")
def doctor(as_json: bool = typer.Option(False, "--json")) -> None:
    """Which Python, packages, simulator backends and devices are found."""
    from solnav.doctor import report

    _emit(_guard(report), as_json)


@bench_app.command("sop")
def bench_sop(
    as_json: bool = typer.Option(False, "--json"),
    runs: int = typer.Option(200, "--runs"),
) -> None:
    """Grid extraction (all three grids) on 640x480 frames: fast vs reference, one core."""
    from solnav.bench.sop import bench_sop as fn

    _emit(_guard(lambda: fn(runs=runs)), as_json)


@bench_app.command("render")
def bench_render(
    scenes: Path | None = typer.Option(None, "--scenes", help="Demo data root (default: generate one)."),
    curve: bool = typer.Option(
        False, "--curve", help="Instead: frames/s against triangle count, 2k to 2M (generated houses)."
    ),
    sizes: str | None = typer.Option(None, "--sizes", help="--curve points, e.g. 2k,20k,2M (default: all)."),
    poses: int = typer.Option(40, "--poses", help="--curve: poses per house."),
    no_habitat: bool = typer.Option(False, "--no-habitat", help="--curve: mesh backend only."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Mesh backend frames/s (224x224, 640x480, sparse) and sparse-vs-full fidelity; with --curve, exact
    frames/s against scene size, mesh vs habitat-sim."""
    if curve:
        from solnav.bench.scale import bench_render_curve

        points = [s.strip() for s in sizes.split(",")] if sizes else None
        _emit(_guard(lambda: bench_render_curve(points, poses, habitat=not no_habitat)), as_json)
        return
    from solnav.bench.render import bench_render as fn

    _emit(_guard(lambda: fn(scenes)), as_json)


@bench_app.command("train")
def bench_train(
    layouts: str = typer.Option("paper,compact", "--layouts", help="Prompt layouts: paper, compact."),
    attention: str = typer.Option("sdpa,eager", "--attention", help="Attention implementations."),
    checkpointing: str = typer.Option("off,on", "--checkpointing", help="Gradient checkpointing: off, on."),
    batch: int = typer.Option(0, "--batch", help="Samples a step (0: 8 on a GPU, 1 on a CPU)."),
    steps: int = typer.Option(0, "--steps", help="Timed steps (0: 10 on a GPU, 2 on a CPU)."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed steps first."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda."),
    dtype: str = typer.Option("auto", "--dtype", help="auto (bf16 on a GPU, fp32 on a CPU), bf16, fp32."),
    layers: int = typer.Option(0, "--layers", help="Fewer layers than the real 28 (quick checks only)."),
    max_memory_gib: float = typer.Option(0.0, "--max-memory-gib", help="Skip larger (0: 7 on a CPU)."),
    steps_per_episode: float = typer.Option(56.0, "--steps-per-episode", help="R2R-CE samples an episode."),
    mfu: float = typer.Option(0.35, "--mfu", help="CPU runs: assumed share of the GPU's peak."),
    timeout: float = typer.Option(3600.0, "--timeout", help="Seconds one configuration may take."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Qwen3-Embedding-0.6B (random weights) LoRA training: samples/s, tokens/s, peak memory per layout,
    attention and checkpointing; GPU-hours of the paper's 10 R2R-CE epochs."""
    from solnav.bench.train import bench_train as fn

    def go() -> Any:
        marks = [s.strip() for s in checkpointing.split(",")]
        bad = [m for m in marks if m not in ("on", "off")]
        if bad:
            raise PipelineError(f"--checkpointing: expected on, off, got {bad[0]!r}")
        lays = tuple(s.strip() for s in layouts.split(","))
        atts = tuple(s.strip() for s in attention.split(","))
        for opt, got, ok in (("--layouts", lays, prompt_styles()), ("--attention", atts, ("sdpa", "eager"))):
            for value in got:
                _choice(opt, value, ok)
        _choice("--dtype", dtype, ("auto", "bf16", "fp32"))
        return fn(
            lays, atts, tuple(m == "on" for m in marks), batch, steps, warmup, device, dtype, layers,
            max_memory_gib, steps_per_episode, mfu, timeout,
        )  # fmt: skip

    _emit(_guard(go), as_json)


@bench_app.command("dagger")
def bench_dagger(
    root: Path = typer.Argument(
        Path("out/dagger_bench"), help="Where scripts/dagger_bench.sh wrote seed-*/."
    ),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """DAgger rounds per training seed, merged: closed loop with intervals, SR against round 0, means."""
    from solnav.bench.dagger import bench_dagger as fn

    result = _guard(lambda: fn(root))
    if as_json:
        _emit(result, True)
        return
    sys.stdout.write(result["table"])


@bench_app.command("surface")
def bench_surface(as_json: bool = typer.Option(False, "--json")) -> None:
    """The walkable surface of a three-floor 50 x 50 m house: build time and memory."""
    from solnav.bench.scale import bench_surface as fn

    _emit(_guard(fn), as_json)


@bench_app.command("conformance")
def bench_conformance(
    scenes: Path | None = typer.Option(None, "--scenes", help="Demo data root (default: generate one)."),
    max_poses: int = typer.Option(30, "--max-poses", help="Poses rendered per camera."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """habitat vs mesh on the demo: grids per field and resolution, drift, geodesics, convert, oracle SR."""
    from solnav.bench.conformance import bench_conformance as fn

    _emit(_guard(lambda: fn(scenes, max_poses)), as_json)


@bench_app.command("convert")
def bench_convert(as_json: bool = typer.Option(False, "--json")) -> None:
    """End-to-end convert frames/s at -j 1 and -j 2, bytes per sample with and without prompt."""
    from solnav.bench.convert import bench_convert as fn

    _emit(_guard(fn), as_json)


@bench_app.command("seg")
def bench_seg(
    model: str | None = typer.Option(
        None, "--model", help="Hub id or local dir (default: random SegFormer-B0)."
    ),
    frames: int = typer.Option(32, "--frames", help="640x480 frames to segment."),
    batch: int = typer.Option(8, "--batch", help="Frames per model call."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, auto."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Recorded-frames path: segmentation model frames/s (batched), grids, video decode frames/s."""
    from solnav.bench.seg import bench_seg as fn

    _emit(_guard(lambda: fn(model, frames, batch, device)), as_json)


@bench_app.command("latency")
def bench_latency(
    checkpoint: Path | None = typer.Option(None, "--checkpoint", help="A train output dir."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Per-step closed-loop latency: render/semantic, grids + prompt, model forward (median)."""
    from solnav.bench.latency import bench_latency as fn

    _emit(_guard(lambda: fn(checkpoint)), as_json)


if __name__ == "__main__":
    app()
