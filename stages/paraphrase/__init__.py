"""LLM paraphrasing of navigation instructions: backends, prompt template, validation, disk cache."""

from stages.paraphrase.backends import Backend, OpenAIBackend, Request, TransformersBackend
from stages.paraphrase.cache import ParaphraseCache, cache_key
from stages.paraphrase.core import ParaphraseConfig, ParaphraseOutcome, make_backend, paraphrase_instructions
from stages.paraphrase.template import DEFAULT_SYSTEM, DEFAULT_USER, Template, load_template
from stages.paraphrase.validate import REASONS, ValidationConfig, check, clean

__all__ = [
    "DEFAULT_SYSTEM",
    "DEFAULT_USER",
    "REASONS",
    "Backend",
    "OpenAIBackend",
    "ParaphraseCache",
    "ParaphraseConfig",
    "ParaphraseOutcome",
    "Request",
    "Template",
    "TransformersBackend",
    "ValidationConfig",
    "cache_key",
    "check",
    "clean",
    "load_template",
    "make_backend",
    "paraphrase_instructions",
]
