"""Prompt text -> token ids for the policy network, shared by training and :class:`Policy` inference.

:class:`PromptEncoder` truncates structure-aware: it never cuts the instruction or the current grid, whole
history blocks go, oldest first, until the prompt fits; a prompt whose instruction + current grid alone do
not fit is an error naming the sample. :class:`ChunkCollator` pads a batch on the side the pooling reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig, history_spans


@dataclass
class TruncationStats:
    """How often truncation happened (reported with the length statistics)."""

    prompts: int = 0
    truncated: int = 0
    blocks_dropped: int = 0
    tokens_before: list[int] = field(default_factory=list)
    tokens_after: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        def stats(values: list[int]) -> dict[str, float]:
            if not values:
                return {}
            a = np.asarray(values)
            return {
                "mean": round(float(a.mean()), 1),
                "p50": float(np.percentile(a, 50)),
                "p95": float(np.percentile(a, 95)),
                "max": int(a.max()),
                "min": int(a.min()),
            }

        return {
            "prompts": self.prompts,
            "truncated": self.truncated,
            "truncated_fraction": round(self.truncated / self.prompts, 4) if self.prompts else 0.0,
            "history_blocks_dropped": self.blocks_dropped,
            "tokens_per_prompt": stats(self.tokens_before),
            "tokens_per_prompt_after_truncation": stats(self.tokens_after),
        }


class PromptEncoder:
    """Tokenize a prompt to at most ``max_length`` tokens (special tokens included) by dropping whole
    history blocks, oldest first, at the spans the prompt module gives for ``cfg``'s style and layout.
    Shared by training and :class:`solnav.pipeline.policy.checkpoint.Policy`."""

    def __init__(self, tokenizer: Any, max_length: int, cfg: PromptConfig) -> None:
        self.tokenizer = tokenizer
        self.max_length = int(max_length)
        self.cfg = cfg

    def _ids(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=True, truncation=False, verbose=False)["input_ids"]

    def encode(
        self, text: str, sample: str | None = None, stats: TruncationStats | None = None
    ) -> tuple[list[int], int]:
        """Token ids and the number of history blocks dropped."""
        ids = self._ids(text)
        n0 = len(ids)
        dropped = 0
        if n0 > self.max_length:
            blocks = history_spans(text, self.cfg)
            sizes = [
                len(self.tokenizer(text[s:e], add_special_tokens=False)["input_ids"]) for _, s, e in blocks
            ]
            excess, est = n0 - self.max_length, 0
            while dropped < len(blocks) and est < excess:
                est += sizes[dropped]
                dropped += 1
            while True:
                cut = sorted(blocks[:dropped], key=lambda b: b[1])
                kept, pos = [], 0
                for _, s, e in cut:
                    kept.append(text[pos:s])
                    pos = e
                kept.append(text[pos:])
                ids = self._ids("".join(kept))
                if len(ids) <= self.max_length:
                    break
                if dropped >= len(blocks):
                    who = f"sample {sample}: " if sample else ""
                    raise PipelineError(
                        f"{who}prompt needs {len(ids)} tokens without any history (instruction + current "
                        f"grid), more than train.max_length={self.max_length}; use a shorter layout (e.g. "
                        "prompt.style='compact', a smaller prompt.current) or a larger max_length"
                    )
                dropped += 1
        if stats is not None:
            stats.prompts += 1
            stats.tokens_before.append(n0)
            stats.tokens_after.append(len(ids))
            if dropped:
                stats.truncated += 1
                stats.blocks_dropped += dropped
        return ids, dropped


class ChunkCollator:
    """Pad a batch with the tokenizer (its padding side follows the pooling) and stack the labels."""

    def __init__(self, tokenizer: Any) -> None:
        self.tokenizer = tokenizer

    def __call__(self, batch: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        enc = self.tokenizer.pad(
            {"input_ids": [b["input_ids"] for b in batch]}, padding=True, return_tensors="pt"
        )
        out = {"input_ids": enc["input_ids"], "attention_mask": enc["attention_mask"]}
        if "labels" in batch[0]:
            out["labels"] = torch.tensor([b["labels"] for b in batch], dtype=torch.long)
        return out
