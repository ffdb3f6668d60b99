"""The public policy API: a ``pipeline run train`` output directory in, action chunks out.

``Policy.from_pretrained(dir)`` rebuilds the encoder the checkpoint names (``package:<module>`` is
re-resolved on this machine, a hub id or local dir used as is, or ``base_model=`` given), loads adapter +
heads and the tokenizer saved with it, and applies the same truncation as training. It carries the
checkpoint's observation spec and prompt config, so prompts are rendered exactly as training rendered
them, and refuses a corpus made with other observation settings. Predictions are deterministic (eval
mode, no dropout)::

    from solnav import Corpus, Policy

    policy = Policy.from_pretrained("out/demo/train")
    corpus = Corpus.open("out/demo/convert")
    rows = corpus.samples("val_unseen", limit=8)
    chunks, probs = policy.predict_rows(corpus, rows)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.obs.actions import ACTION_NAMES, CHUNK_SIZE, NUM_ACTIONS
from solnav.pipeline.obs.grids import Frame
from solnav.pipeline.obs.prompt import PromptConfig, prompt_config_from_dict, render_prompt, style_of
from solnav.pipeline.portable import resolve_published
from solnav.pipeline.spec import SPEC_FILE, ObservationSpec, check_spec

CONFIG_FILE = "train_config.json"
PromptSource = Literal["auto", "stored", "frames"]
"""Where scored prompts come from (:func:`corpus_prompts`)."""


def _load_info(root: Path) -> dict[str, Any]:
    cfg_file = root / CONFIG_FILE
    if not cfg_file.is_file():
        raise PipelineError(f"{root}: no {CONFIG_FILE} (not a train output dir)")
    if not (root / "adapter_config.json").is_file():
        raise PipelineError(f"{root}: no adapter_config.json (training did not finish)")
    info = read_json(cfg_file)
    try:
        info["config"]["pooling"]
    except (KeyError, TypeError) as exc:
        raise PipelineError(f"{cfg_file}: malformed (no {exc})") from None
    return info


def _load_spec(root: Path, info: dict[str, Any]) -> ObservationSpec | None:
    """The checkpoint's observation spec. ``train_config.json`` says whether training wrote one (its
    corpora recorded one), so a deleted file is refused: the spec check would otherwise be skipped in
    silence."""
    path = root / SPEC_FILE
    if not path.is_file():
        if info.get("observation_spec"):
            raise PipelineError(
                f"{path}: missing; {CONFIG_FILE} records that training wrote it, and evaluation and "
                "prediction check observations against it"
            )
        return None
    return ObservationSpec.from_dict(read_json(path), str(path))


def _local_source(root: Path, source: str) -> str:
    """``model_source`` as recorded: a local dir is written relative to the checkpoint (it is published),
    a hub id or ``package:`` name as is."""
    if source.startswith("package:") or Path(source).is_absolute():
        return source
    local = Path(resolve_published(source, root))
    return str(local) if local.is_dir() else source


def checkpoint_files(root: Path) -> list[Path]:
    """Every file of a train output a policy loads (weights, configs, spec, tokenizer), not the Trainer's
    intermediate ``checkpoints/``, caches, logs or the lock."""
    skip = ("checkpoints", ".cache", "_logs", ".lock")
    return sorted(
        p for p in Path(root).rglob("*") if p.is_file() and p.relative_to(root).parts[0] not in skip
    )


class Policy:
    """A loaded SOL-Nav policy: ``predict(prompts) -> (chunks int64 (B, 4), probs float32 (B, 4, 4))``."""

    def __init__(self, model: Any, tokenizer: Any, root: Path, info: dict[str, Any]) -> None:
        from solnav.pipeline.policy.encoding import PromptEncoder

        self.model = model
        self.tokenizer = tokenizer
        self.root = Path(root)
        self.info = info
        self.prompt_config = (
            prompt_config_from_dict(info["prompt"], str(root / CONFIG_FILE))
            if info.get("prompt")
            else PromptConfig()
        )
        self.encoder = PromptEncoder(tokenizer, int(info["max_length"]), self.prompt_config)
        data_prompt = info.get("data_prompt")
        self.data_prompt = (
            prompt_config_from_dict(data_prompt, str(root / CONFIG_FILE)) if data_prompt else None
        )
        self.spec = _load_spec(self.root, info)
        self.id2label = {
            int(k): v for k, v in (info.get("id2label") or dict(enumerate(ACTION_NAMES))).items()
        }
        self.device = next(model.parameters()).device
        self.base_source: str | None = None
        """Where the base encoder was loaded from (a local dir or hub id; set by :meth:`from_pretrained`)."""

    @classmethod
    def from_pretrained(
        cls, path: str | Path, device: str | None = None, base_model: str | None = None
    ) -> Policy:
        """Load a train output dir (on ``device``; default cuda if visible, else cpu). ``base_model``: where
        to load the encoder from when the recorded source is not available here (a local dir or hub id)."""
        import torch

        from solnav.pipeline.policy.model import load_policy, load_tokenizer, resolve_model_source

        root = Path(path)
        info = _load_info(root)
        cfg = info["config"]
        source = resolve_model_source(base_model or _local_source(root, info["model_source"]))
        tokenizer = load_tokenizer(str(root / "tokenizer"), cfg["pooling"])
        model = load_policy(
            root,
            source,
            pooling=cfg["pooling"],
            head=cfg["head"],
            head_hidden=cfg["head_hidden"],
            encoder_layers=int(cfg.get("encoder_layers", 0)),
            aux_steps=int(cfg.get("aux_previous", 0)),
        )
        model.to(torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu")))
        policy = cls(model, tokenizer, root, info)
        policy.base_source = source
        return policy

    # --- prompts ---

    def render(self, frames: Sequence[Frame], instruction: str, actions: Sequence[int] | None = None) -> str:
        """The prompt this policy reads for ``frames`` (oldest first, current last), with its own config."""
        return render_prompt(frames, instruction, self.prompt_config, actions)

    def check_corpus(self, corpus: Corpus, allow: Sequence[str] = ()) -> list[dict[str, Any]]:
        """Refuse a corpus whose observation spec differs from the one this policy was trained under
        (its prompt may equal the policy's or the training corpus's; keys in ``allow`` may differ and
        are returned). A corpus or checkpoint without a spec is not checked."""
        if self.spec is None or corpus.spec is None:
            return []
        want = self.spec
        if self.data_prompt is not None and corpus.spec.prompt != self.prompt_config:
            # stored prompts of another layout are fine if they are the training corpus's: compare with it
            want = want.with_changes(prompt=self.data_prompt)
        return check_spec(
            want,
            corpus.spec,
            what=f"corpus {corpus.root}",
            reference=f"checkpoint {self.root}",
            allow=allow,
            hint="pass --allow-mismatch {key} to score it anyway (prompts are then rendered from its frames)",
        )

    def prompts_for(
        self, corpus: Corpus, rows: Sequence[dict[str, Any]], source: PromptSource = "auto"
    ) -> list[str]:
        """The texts of corpus rows as this policy reads them (:func:`corpus_prompts` with its config)."""
        return corpus_prompts(corpus, rows, self.prompt_config, source)

    # --- prediction ---

    def logits(self, prompts: Sequence[str], batch_size: int = 16) -> np.ndarray:
        """(B, 4, 4) float32 raw scores."""
        import torch

        from solnav.pipeline.policy.encoding import ChunkCollator

        if isinstance(prompts, str):
            raise PipelineError("predict: expected a list of prompts, got one string")
        for i, text in enumerate(prompts):
            style, reads = style_of(text), self.prompt_config.style
            if style is not None and style != reads:
                raise PipelineError(
                    f"predict: prompt {i} is in style {style!r}, this policy reads {reads!r} prompts; "
                    "render them with policy.render(...) or use policy.predict_rows(corpus, rows)"
                )
        collate = ChunkCollator(self.tokenizer)
        out = []
        with torch.inference_mode():
            for i in range(0, len(prompts), batch_size):
                batch = collate(
                    [{"input_ids": self.encoder.encode(p)[0]} for p in prompts[i : i + batch_size]]
                )
                batch = {k: v.to(self.device) for k, v in batch.items()}
                out.append(self.model(**batch)["logits"].float().cpu().numpy())
        if not out:
            return np.zeros((0, CHUNK_SIZE, NUM_ACTIONS), dtype=np.float32)
        return np.concatenate(out).astype(np.float32)

    def predict(self, prompts: Sequence[str], batch_size: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Action chunks (argmax per step, SOL-Nav ids) and their softmax probabilities."""
        z = self.logits(prompts, batch_size)
        z = z - z.max(-1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(-1, keepdims=True)
        return p.argmax(-1).astype(np.int64), p.astype(np.float32)

    def predict_frames(
        self, frames: Sequence[Frame], instruction: str, actions: Sequence[int] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """One step from grids: the chunk (4,) and its probabilities (4, 4)."""
        chunks, probs = self.predict([self.render(frames, instruction, actions)])
        return chunks[0], probs[0]

    def predict_rows(
        self,
        corpus: Corpus,
        rows: Sequence[dict[str, Any]],
        batch_size: int = 16,
        prompts: PromptSource = "auto",
    ) -> tuple[np.ndarray, np.ndarray]:
        """Chunks and probabilities for corpus rows (``Corpus.samples``)."""
        return self.predict(self.prompts_for(corpus, rows, prompts), batch_size)

    def selection_keys(self, split: str) -> set[str]:
        """The trajectories (``frames_key``) of ``split`` that selected this checkpoint (its
        ``train.selection`` held-out set; empty for another split or a checkpoint without one)."""
        path = self.root / "metrics.json"
        if not path.is_file():
            return set()
        doc = read_json(path, "train metrics")  # malformed or too deep: named, the one JSON rule
        selection = (doc.get("selection") if isinstance(doc, dict) else None) or {}
        return set(selection.get("held_out") or []) if selection.get("split") == split else set()

    def reads(
        self,
        corpus: Corpus,
        split: str,
        *,
        limit: int = 400,
        seed: int = 0,
        batch_size: int = 32,
        allow: Sequence[str] = (),
        include_selection: bool = False,
    ) -> dict[str, Any]:
        """What this policy reads (:func:`solnav.pipeline.policy.reads.reading_report`) on ``limit`` seeded
        samples of ``split``, without the trajectories that selected it unless ``include_selection``."""
        from solnav.pipeline.policy.reads import reading_report

        self.check_corpus(corpus, allow)
        exclude = set() if include_selection else self.selection_keys(split)
        return reading_report(
            self, corpus, split, limit=limit, seed=seed, batch_size=batch_size, exclude=exclude
        )

    def score(
        self,
        corpus: Corpus,
        split: str,
        *,
        limit: int = 0,
        batch_size: int = 16,
        allow: Sequence[str] = (),
        prompts: PromptSource = "auto",
    ) -> dict[str, Any]:
        """Teacher-forced scores of a corpus split, the one offline scorer (``pipeline score``, eval's
        offline block): per-step accuracy, chunk exact match, accuracy on the first step of each episode,
        per-class precision / recall, confusion, the majority baseline of the training labels
        (:func:`~solnav.pipeline.policy.metrics.chunk_metrics`). ``prompts``: see :func:`corpus_prompts`."""
        from solnav.pipeline.policy.metrics import chunk_metrics

        allowed = self.check_corpus(corpus, allow)
        rows = score_rows(corpus, split, limit)
        chunks, _ = self.predict_rows(corpus, rows, batch_size, prompts)
        labels = np.asarray([r["actions"] for r in rows], dtype=np.int64)
        steps = np.asarray([r["step"] for r in rows], dtype=np.int64)
        report = chunk_metrics(chunks, labels, self.info.get("majority_classes"), steps)
        return {
            "checkpoint": str(self.root),
            "corpus": str(corpus.root),
            "split": split,
            **report,
            "spec_mismatches_allowed": allowed,
        }


SCORE_COLUMNS = [
    "sample_id", "split", "instruction", "step", "actions", "frames_key", "frame_steps", "prompt",
    "prompt_style",
]  # fmt: skip
"""The samples columns the teacher-forced score reads (plus ``noise`` / ``noise_seed`` where recorded)."""


def score_rows(corpus: Corpus, split: str, limit: int = 0) -> list[dict[str, Any]]:
    """The first ``limit`` rows (0: all) of a split with the columns scoring reads; an empty split is
    refused."""
    columns = SCORE_COLUMNS + (
        ["noise", "noise_seed"] if corpus.has_columns(split, ["noise", "noise_seed"]) else []
    )
    rows = corpus.samples(split, columns, limit)
    if not rows:
        raise PipelineError(f"{corpus.root}/samples: split {split!r} has no samples")
    return rows


def corpus_prompts(
    corpus: Corpus, rows: Sequence[dict[str, Any]], cfg: PromptConfig, source: PromptSource = "auto"
) -> list[str]:
    """The prompt texts of corpus rows for prompt config ``cfg``. ``auto``: the corpus reader's one rule
    (:meth:`Corpus.prompt`: the stored prompt when the corpus stores what ``cfg`` renders, else rendered
    from the frames with the row's recorded noise); ``stored``: the stored prompts, refused naming a
    sample when they are null or not what ``cfg`` renders; ``frames``: always rendered from the frames."""
    if source == "stored":
        matches = corpus.stored_matches(cfg)
        bad = next(
            (r for r in rows if not matches or r["prompt"] is None or r["prompt_style"] != cfg.style), None
        )
        if bad is not None:
            raise PipelineError(
                f"{corpus.root}/samples: sample {bad['sample_id']}: field 'prompt' is null or not what the "
                f"prompt config renders (stored style {bad['prompt_style']!r}, wanted {cfg.style!r}; use "
                "prompts='frames')"
            )
        return [r["prompt"] for r in rows]
    splits = sorted({str(r["frames_key"]).split("/", 1)[0] for r in rows})
    if source == "frames":
        store = corpus.frames(sorted(cfg.resolutions()), splits)
        return [corpus.render(r, cfg, store) for r in rows]
    store = corpus.prompt_frames(cfg, splits, rows)  # the corpus's rule for whether frames are needed
    return [corpus.prompt(r, cfg, store) for r in rows]
