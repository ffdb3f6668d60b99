"""The rows augment derives from one input sample: the original (with provenance columns), its
paraphrases and its noisy copies, each with its prompt rendered from the frames with the recorded noise."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from solnav.pipeline.config import to_dict
from solnav.pipeline.corpus import (
    Corpus,
    FrameStore,
)
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.noise import NoiseConfig
from solnav.pipeline.obs.prompt import PromptConfig, PromptTemplate

ORIGINAL = "original"
"""``instruction_source`` of a row that keeps the input's instruction."""
NO_NOISE_SEED = -1

if TYPE_CHECKING:
    from solnav.stages.augment import AugmentConfig


def noisy_prompt(
    corpus: Corpus, row: dict[str, Any], noise: NoiseConfig, seed: int, cfg: PromptConfig, store: FrameStore
) -> str:
    """The prompt of a noisy row: what :meth:`Corpus.render` gives for the row's ``noise`` / ``noise_seed``
    (so train and every reader re-create it from the frames)."""
    return corpus.render(row, cfg, store, noise=(noise, seed))


def noise_seed(seed: int, sample_id: str) -> int:
    """A row's noise seed: 63 bits of sha256(seed, sample_id), so every copy draws its own noise."""
    digest = hashlib.sha256(f"{seed}\x00{sample_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


@dataclass
class ShardCounts:
    originals: int = 0
    paraphrased: int = 0
    noisy: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)

    @property
    def total(self) -> int:
        return self.originals + self.paraphrased + self.noisy


class Deriver:
    """Builds the rows of one samples shard."""

    def __init__(
        self,
        cfg: AugmentConfig,
        prompt_cfg: PromptConfig,
        corpus: Corpus,
        store: FrameStore | None,
        variants: dict[str, list[str]],
        source: str,
    ) -> None:
        self.cfg = cfg
        self.prompt_cfg = prompt_cfg
        self.corpus = corpus
        self.store = store
        self.variants = variants
        self.source = source
        self.noise_text = json.dumps(to_dict(cfg.noise), sort_keys=True)
        self.verified = False

    def _template(self, row: dict[str, Any]) -> PromptTemplate:
        """The row's clean prompt with a placeholder for the instruction (shared by its paraphrases)."""
        if self.store is None:
            raise _RowProblem("no_frames", "the input has no frames shards")
        try:
            return self.corpus.template(row, self.prompt_cfg, self.store)
        except PipelineError as exc:
            raise _RowProblem("no_frames", str(exc)) from None

    def rows(
        self, row: dict[str, Any], augment: bool, counts: ShardCounts, path: Path
    ) -> list[dict[str, Any]]:
        """The original row and (if ``augment``) its variants and noise copies."""
        base = {
            **row,
            "source_sample_id": row["sample_id"],
            "instruction_source": ORIGINAL,
            "noise": "{}",
            "noise_seed": NO_NOISE_SEED,
        }
        out = [base]
        counts.originals += 1
        variants = list(self.variants.get(row["instruction"], ())) if augment else []
        copies = self.cfg.noise_copies if augment else 0
        missing = row["prompt"] is None
        verify = self.cfg.verify_prompts and not self.verified and not missing and self.store is not None
        template = None
        if self.cfg.write_prompt and (variants or copies or missing or verify):
            try:
                if self.store is None:
                    raise _RowProblem("no_frames", "the input has no frames shards")
                if variants or missing or verify:
                    template = self._template(row)
            except _RowProblem as exc:
                if variants or copies or missing:
                    counts.skipped.append(
                        {"sample_id": row["sample_id"], "reason": exc.reason, "detail": str(exc)}
                    )
                return out
        if verify and template is not None:
            if template.fill(row["instruction"]) != row["prompt"]:
                raise PipelineError(
                    f"{path}: sample {row['sample_id']}: field 'prompt': re-rendering it from frames with "
                    f"prompt config {to_dict(self.prompt_cfg)} gives a different text; set augment.prompt "
                    "to the config the input was rendered with (or augment.verify_prompts = false)"
                )
            self.verified = True
        if template is not None and missing:
            base["prompt"] = template.fill(row["instruction"])
        clean = [base]
        for k, text in enumerate(variants, start=1):
            clean.append(
                {
                    **base,
                    "sample_id": f"{row['sample_id']}#p{k}",
                    "instruction_id": f"{row['instruction_id']}#p{k}",
                    "instruction": text,
                    "instruction_source": self.source,
                    # the narration's word timings are the original instruction's, not a paraphrase's
                    **({"timed_instruction": None} if "timed_instruction" in base else {}),
                    "prompt": template.fill(text) if template is not None else None,
                }
            )
        counts.paraphrased += len(clean) - 1
        out += clean[1:]
        for c in clean if self.cfg.noise_variants else clean[:1]:
            for j in range(1, copies + 1):
                sid = f"{c['sample_id']}n{j}" if "#" in c["sample_id"] else f"{c['sample_id']}#n{j}"
                seed = noise_seed(self.cfg.seed, sid)
                prompt = None
                if self.cfg.write_prompt:
                    try:
                        assert self.store is not None
                        prompt = noisy_prompt(
                            self.corpus, c, self.cfg.noise, seed, self.prompt_cfg, self.store
                        )
                    except PipelineError as exc:
                        counts.skipped.append({"sample_id": sid, "reason": "noise_error", "detail": str(exc)})
                        continue
                out.append(
                    {**c, "sample_id": sid, "noise": self.noise_text, "noise_seed": seed, "prompt": prompt}
                )
                counts.noisy += 1
        return out


class _RowProblem(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
