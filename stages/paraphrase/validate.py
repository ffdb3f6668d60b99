"""Checks a paraphrase must pass before it is written; a rejected one is counted by reason, never kept.

Rules, in order (the first failing one is the reason):

- ``empty``: no word left after trimming whitespace, surrounding quotes and ``<think>`` blocks.
- ``invalid_text``: not writable as UTF-8 (a lone surrogate, e.g. from a ``\\ud800`` escape in JSON).
- ``multiline``: more than one non-empty line (a list of options, an explanation after the answer).
- ``boilerplate``: chat preamble or refusal ("Sure, here is...", "Paraphrase:", "As an AI...").
- ``too_short`` / ``too_long``: character length outside ``[min_ratio, max_ratio]`` x the original's.
- ``copy``: equal to the original after lower-casing and dropping punctuation, or a word-level similarity
  of at least ``max_similarity`` (``difflib``), i.e. a change too small to add diversity.
- ``language``: its detected language (py3langid) differs from the original's.
- ``landmarks``: it keeps less than ``min_word_overlap`` of the original's content words (English function
  words aside, a trailing plural ``s`` ignored): landmarks must survive, and fluent gibberish fails here.
- ``directions``: for English, the sequence of ``left`` / ``right`` words differs from the original's, so a
  paraphrase that swaps or drops a turn is dropped (the action labels are the original's).
- ``duplicate``: same normalised text as a variant already accepted for this instruction.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

from solnav.pipeline.episodes import text_problem

REASONS = (
    "empty",
    "invalid_text",
    "multiline",
    "boilerplate",
    "too_short",
    "too_long",
    "copy",
    "language",
    "landmarks",
    "directions",
    "duplicate",
)

_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_QUOTES = "\"'`\u201c\u201d\u2018\u2019\u00ab\u00bb"
_BOILERPLATE = re.compile(
    r"^\s*(sure\b|certainly\b|of course\b|okay\b|ok\b|absolutely\b|here\s+(is|are|'s)\b|here's\b|"
    r"as an ai\b|i'm sorry\b|i am sorry\b|i cannot\b|i can't\b|i can\s+not\b|unfortunately\b|"
    r"(the\s+)?(paraphrased?|rewritten|new|revised)(\s+\w+){0,2}\s*:|instruction\s*:|answer\s*:|output\s*:)",
    re.IGNORECASE,
)
_BOILERPLATE_ANYWHERE = re.compile(
    r"\b(paraphrase[sd]?|rephrased|rewritten version|original instruction|as an ai language model)\b",
    re.IGNORECASE,
)


@cache
def _word() -> Any:
    """``regex``'s \\w includes combining marks, so Devanagari / Telugu words are not cut at their vowel
    signs (imported on first use: the augment extra is needed only to paraphrase)."""
    import regex

    return regex.compile(r"\w+")


_DIRECTION = re.compile(r"\b(left|right)\b", re.IGNORECASE)


@dataclass(frozen=True)
class ValidationConfig:
    """Bounds of the checks (the ``augment.paraphrase`` keys of the same names)."""

    min_length_ratio: float = 0.5
    max_length_ratio: float = 2.0
    max_similarity: float = 0.95
    min_word_overlap: float = 0.5
    check_language: bool = True
    check_directions: bool = True


def clean(text: str) -> str:
    """Drop reasoning blocks, surrounding whitespace and one pair of surrounding quotes."""
    text = _THINK.sub("", text).strip()
    if len(text) >= 2 and text[0] in _QUOTES and text[-1] in _QUOTES:
        text = text[1:-1].strip()
    return text


def normalize(text: str) -> str:
    """Lower-case words only: the form copies and duplicates are compared in."""
    return " ".join(_word().findall(text.lower()))


@lru_cache(maxsize=65536)
def detect_language(text: str) -> str:
    """ISO 639-1 code of ``text`` (py3langid: a deterministic naive Bayes model shipped in the package)."""
    import py3langid

    return py3langid.classify(text)[0]


# A short English function-word list (no NLP dependency for one set): what is left of an instruction is
# its landmarks, actions and directions.
_STOP = frozenset((
    "a", "an", "the", "and", "or", "then", "to", "of", "in", "on", "at", "by", "for", "from", "with",
    "into", "onto", "past", "through", "toward", "towards", "up", "down", "you", "your", "it", "its",
    "this", "that", "there", "here", "is", "are", "be", "until", "when", "where", "while", "as", "so",
    "just", "once", "again", "go", "walk", "turn", "move", "head", "make", "take", "continue", "proceed",
    "keep",
))  # fmt: skip


def _content_words(norm: str) -> set[str]:
    words = set()
    for w in norm.split():
        if w in _STOP:
            continue
        words.add(w[:-1] if len(w) > 3 and w.endswith("s") and not w.endswith("ss") else w)
    return words


def _is_english(language: str, original: str) -> bool:
    if language:
        return language.lower().split("-")[0] == "en"
    return detect_language(original) == "en"


def check(
    original: str, candidate: str, accepted: set[str], cfg: ValidationConfig, language: str = ""
) -> str:
    """The rejection reason for ``candidate`` (already :func:`clean`-ed), or ``""`` if it is accepted.

    ``accepted`` holds the normalised variants already kept for this instruction; ``language`` is the
    sample's language tag (``en-US``), used only to decide whether the English-only direction check applies.
    """
    norm, norm0 = normalize(candidate), normalize(original)
    if not norm:
        return "empty"
    if text_problem(candidate) is not None:
        return "invalid_text"
    if sum(1 for line in candidate.splitlines() if line.strip()) > 1:
        return "multiline"
    if _BOILERPLATE.match(candidate) or _BOILERPLATE_ANYWHERE.search(candidate):
        return "boilerplate"
    n0 = max(len(original.strip()), 1)
    if len(candidate) < cfg.min_length_ratio * n0:
        return "too_short"
    if len(candidate) > cfg.max_length_ratio * n0:
        return "too_long"
    if (
        norm == norm0
        or difflib.SequenceMatcher(None, norm.split(), norm0.split()).ratio() >= cfg.max_similarity
    ):
        return "copy"
    if cfg.check_language and detect_language(candidate) != detect_language(original):
        return "language"
    words0 = _content_words(norm0)
    if words0 and len(words0 & _content_words(norm)) < cfg.min_word_overlap * len(words0):
        return "landmarks"
    if (
        cfg.check_directions
        and _is_english(language, original)
        and [w.lower() for w in _DIRECTION.findall(candidate)]
        != [w.lower() for w in _DIRECTION.findall(original)]
    ):
        return "directions"
    if norm in accepted:
        return "duplicate"
    return ""
