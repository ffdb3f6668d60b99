"""Paraphrase each unique instruction K times through a backend, with a disk cache and validation.

Candidates of an instruction are sampled with seeds ``seed, seed + 1, ...``; the first round asks for K,
later rounds ask only for what the rejections left missing, up to ``max_candidates`` per instruction. A
candidate comes from the cache when its (backend, model, template, instruction, seed) was answered before,
so a rerun after a crash or with a new validation bound makes no repeated calls.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from solnav.pipeline.errors import PipelineError
from solnav.stages.paraphrase.backends import Backend, OpenAIBackend, Request, TransformersBackend
from solnav.stages.paraphrase.cache import ParaphraseCache, cache_key
from solnav.stages.paraphrase.template import Template, load_template
from solnav.stages.paraphrase.validate import REASONS, ValidationConfig, check, clean, normalize

DEFAULT_BASE_URL = "http://127.0.0.1:8000/v1"


@dataclass
class ParaphraseConfig:
    """``[augment.paraphrase]``: which model rewrites instructions, how it is asked, what is kept."""

    backend: Literal["none", "openai", "transformers"] = "none"
    variants: int = 2
    max_candidates: int = 0
    model: str = ""
    base_url: str = ""
    api_key: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    template: Path | None = None
    seed: int = 0
    temperature: float = 0.8
    top_p: float = 0.95
    max_new_tokens: int = 160
    concurrency: int = 8
    timeout_s: float = 60.0
    retries: int = 4
    backoff_s: float = 1.0
    max_backoff_s: float = 30.0
    unreachable_after: int = 3
    batch_size: int = 8
    device: str = "auto"
    dtype: str = "auto"
    cache: Path | None = None
    min_length_ratio: float = 0.5
    max_length_ratio: float = 2.0
    max_similarity: float = 0.95
    min_word_overlap: float = 0.5
    check_language: bool = True
    check_directions: bool = True

    def __post_init__(self) -> None:
        if self.variants < 0:
            raise PipelineError(f"augment.paraphrase.variants: expected >= 0, got {self.variants}")
        if self.max_candidates and self.max_candidates < self.variants:
            raise PipelineError(
                f"augment.paraphrase.max_candidates: {self.max_candidates} < variants ({self.variants})"
            )
        if not 0 < self.min_length_ratio <= 1 <= self.max_length_ratio:
            raise PipelineError("augment.paraphrase: need 0 < min_length_ratio <= 1 <= max_length_ratio")

    @property
    def enabled(self) -> bool:
        return self.backend != "none" and self.variants > 0

    @property
    def candidates(self) -> int:
        return self.max_candidates or 2 * self.variants

    def resolved(self) -> ParaphraseConfig:
        """A copy with model / base URL / key filled from the environment (``OPENAI_BASE_URL``,
        ``SOLNAV_LLM_MODEL``, ``api_key_env``)."""
        import dataclasses

        return dataclasses.replace(
            self,
            model=self.model or os.environ.get("SOLNAV_LLM_MODEL", ""),
            base_url=self.base_url or os.environ.get("OPENAI_BASE_URL", DEFAULT_BASE_URL),
            api_key=self.api_key or os.environ.get(self.api_key_env, ""),
        )

    OPERATIONAL = frozenset(
        {
            "base_url",
            "api_key",
            "api_key_env",
            "concurrency",
            "timeout_s",
            "retries",
            "backoff_s",
            "max_backoff_s",
            "unreachable_after",
            "batch_size",
            "device",
            "dtype",
            "cache",
        }
    )
    """Keys that change how answers are fetched, not which answers are kept (not in the job hash)."""

    def identity(self) -> dict[str, Any]:
        """The keys that decide the output (hashed into the job's config hash)."""
        from solnav.pipeline.config import to_dict

        return {k: v for k, v in to_dict(self).items() if k not in self.OPERATIONAL}

    def public(self) -> dict[str, Any]:
        """What is stored in manifests: everything but the key."""
        from solnav.pipeline.config import to_dict

        doc = to_dict(self)
        doc["api_key"] = "***" if self.api_key else ""
        return doc


def make_backend(cfg: ParaphraseConfig) -> Backend:
    """The backend ``cfg`` names (``cfg`` already :meth:`ParaphraseConfig.resolved`)."""
    if cfg.backend == "openai":
        return OpenAIBackend(
            cfg.base_url,
            cfg.model,
            cfg.api_key,
            concurrency=cfg.concurrency,
            timeout_s=cfg.timeout_s,
            retries=cfg.retries,
            backoff_s=cfg.backoff_s,
            max_backoff_s=cfg.max_backoff_s,
            unreachable_after=cfg.unreachable_after,
            temperature=cfg.temperature,
            top_p=cfg.top_p,
            max_tokens=cfg.max_new_tokens,
        )
    if cfg.backend == "transformers":
        return TransformersBackend(
            cfg.model,
            device=cfg.device,
            dtype=cfg.dtype,
            batch_size=cfg.batch_size,
            temperature=cfg.temperature,
            top_p=cfg.top_p,
            max_new_tokens=cfg.max_new_tokens,
        )
    raise PipelineError(f"augment.paraphrase.backend: {cfg.backend!r} has no backend to make")


@dataclass
class ParaphraseOutcome:
    """Accepted variants per instruction (in seed order) and the counts the manifest reports."""

    variants: dict[str, list[str]] = field(default_factory=dict)
    instructions: int = 0
    requests: int = 0
    cache_hits: int = 0
    calls: int = 0
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    failed_instructions: int = 0
    failed: set[str] = field(default_factory=set)
    """The instructions whose requests failed (none answered): a rerun asks for them again."""
    short_instructions: int = 0
    seconds: float = 0.0

    def summary(self) -> dict[str, Any]:
        return {
            "instructions": self.instructions,
            "instructions_paraphrased": sum(1 for v in self.variants.values() if v),
            "instructions_failed": self.failed_instructions,
            "instructions_short": self.short_instructions,
            "requests": self.requests,
            "cache_hits": self.cache_hits,
            "calls": self.calls,
            "accepted": self.accepted,
            "rejected": {r: self.rejected[r] for r in REASONS if self.rejected[r]},
            "rejected_total": sum(self.rejected.values()),
            "errors": dict(sorted(self.errors.items())),
            "seconds": round(self.seconds, 3),
        }


class _Progress:
    """Rich progress over instructions: rate, cache hits, rejections (a no-op when off)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from solnav.pipeline.report import console

        self.bar = Progress(
            TextColumn("paraphrase"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn(
                "{task.fields[rate]:.1f} instr/s  {task.fields[hits]} cache hits  {task.fields[rej]} rejected"
            ),
            TimeElapsedColumn(),
            console=console,
        )
        self.bar.start()
        self.task = self.bar.add_task("paraphrase", total=total, rate=0.0, hits=0, rej=0)
        self.t0 = time.perf_counter()

    def update(self, done: int, hits: int, rej: int) -> None:
        if self.bar is None:
            return
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.task, completed=done, rate=rate, hits=hits, rej=rej)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def paraphrase_instructions(
    items: Sequence[tuple[str, str]],
    cfg: ParaphraseConfig,
    cache_path: Path,
    *,
    backend: Backend | None = None,
    progress: bool = False,
) -> ParaphraseOutcome:
    """Paraphrase the unique instructions of ``items`` (``(instruction, language)`` pairs).

    ``cfg`` must be resolved. The backend is built only when some candidate is not cached, so a fully
    cached rerun never loads a model or opens a connection. Failures keep the instruction without
    variants and are counted; nothing here raises for a bad answer.
    """
    t0 = time.perf_counter()
    language: dict[str, str] = {}
    for text, lang in items:
        language.setdefault(text, lang)
    bar = _Progress(len(language), progress)
    with ParaphraseCache(cache_path) as cache:
        run = _Run(cfg, language, cache, bar, backend)
        try:
            open_list = sorted(language)
            while open_list:
                open_list = run.round(open_list)
        finally:
            bar.close()
            if run.made is not None and backend is None:
                run.made.close()
    out = run.out
    out.failed = {t for t in run.failed if not out.variants[t]}
    out.failed_instructions = len(out.failed)
    out.short_instructions = sum(1 for t, v in out.variants.items() if 0 < len(v) < cfg.variants)
    out.seconds = time.perf_counter() - t0
    return out


class _Run:
    """The state of one :func:`paraphrase_instructions` call: what each instruction was asked, what it
    kept, and the backend once one was needed."""

    def __init__(
        self,
        cfg: ParaphraseConfig,
        language: dict[str, str],
        cache: ParaphraseCache,
        bar: _Progress,
        backend: Backend | None,
    ) -> None:
        self.cfg, self.language, self.cache, self.bar, self.backend = cfg, language, cache, bar, backend
        self.template: Template = load_template(cfg.template)
        self.vcfg = ValidationConfig(
            min_length_ratio=cfg.min_length_ratio,
            max_length_ratio=cfg.max_length_ratio,
            max_similarity=cfg.max_similarity,
            min_word_overlap=cfg.min_word_overlap,
            check_language=cfg.check_language,
            check_directions=cfg.check_directions,
        )
        self.out = ParaphraseOutcome(variants={t: [] for t in language}, instructions=len(language))
        self.seen: dict[str, set[str]] = {t: set() for t in language}
        self.tried: Counter[str] = Counter()
        self.failed: set[str] = set()
        self.done = 0
        self.made: Backend | None = None

    def key(self, text: str, seed: int) -> str:
        return cache_key(self.cfg.backend, self.cfg.model, self.template.digest, text, seed)

    def round(self, open_list: list[str]) -> list[str]:
        """A round: each open instruction asks for the variants it still lacks, with fresh seeds; the
        instructions that need another round."""
        cfg, out = self.cfg, self.out
        seeds: dict[str, list[int]] = {}
        for text in open_list:
            need = min(cfg.variants - len(out.variants[text]), cfg.candidates - self.tried[text])
            seeds[text] = [cfg.seed + self.tried[text] + k for k in range(need)]
            self.tried[text] += need
            out.requests += need
        answers: dict[tuple[str, int], str] = {}
        missing: list[Request] = []
        pending: Counter[str] = Counter()
        for text, text_seeds in seeds.items():
            for seed in text_seeds:
                hit = self.cache.get(self.key(text, seed))
                if hit is None:
                    missing.append(Request(text, seed, self.template.messages(text, self.language[text])))
                    pending[text] += 1
                else:
                    answers[(text, seed)] = hit
                    out.cache_hits += 1
        still: list[str] = []
        for text in seeds:
            if not pending[text]:
                self.settle(text, seeds[text], answers, still)
        self.update_bar()
        if missing:
            self.ask(missing, seeds, answers, pending, still)
        return sorted(still)

    def ask(
        self,
        missing: list[Request],
        seeds: dict[str, list[int]],
        answers: dict[tuple[str, int], str],
        pending: Counter[str],
        still: list[str],
    ) -> None:
        """Send the uncached requests; cache each answer, and judge an instruction once all of its
        requests of the round are back."""
        cfg, out = self.cfg, self.out
        if self.made is None:
            self.made = self.backend or make_backend(cfg)
        # closing(): on an interrupt the backend drops its queue at once, not at GC.
        with closing(self.made.generate(missing)) as answered:
            for i, text_out, error in answered:
                req = missing[i]
                out.calls += 1
                if error is not None:
                    out.errors[error.split(":")[0]] += 1
                    self.failed.add(req.instruction)
                else:
                    key = self.key(req.instruction, req.seed)
                    digest = self.template.digest
                    self.cache.put(key, cfg.backend, cfg.model, digest, req.instruction, req.seed, text_out)
                    answers[(req.instruction, req.seed)] = text_out
                pending[req.instruction] -= 1
                if not pending[req.instruction]:
                    self.settle(req.instruction, seeds[req.instruction], answers, still)
                    self.update_bar()

    def settle(
        self, text: str, seeds: list[int], answers: dict[tuple[str, int], str], still: list[str]
    ) -> None:
        """Judge a fully answered instruction's answers in seed order (independent of arrival order);
        queue it for the next round or count it done."""
        out = self.out
        for seed in seeds:
            if (text, seed) not in answers:
                continue
            cand = clean(answers.pop((text, seed)))
            reason = check(text, cand, self.seen[text], self.vcfg, self.language[text])
            if reason:
                out.rejected[reason] += 1
                continue
            self.seen[text].add(normalize(cand))
            out.variants[text].append(cand)
            out.accepted += 1
        more = len(out.variants[text]) < self.cfg.variants and self.tried[text] < self.cfg.candidates
        if more and text not in self.failed:
            still.append(text)
        else:
            self.done += 1

    def update_bar(self) -> None:
        self.bar.update(self.done, self.out.cache_hits, sum(self.out.rejected.values()))
