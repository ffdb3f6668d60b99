"""Batch stages: each is a function of shards (or episodes) -> shards, resumable and manifest-backed."""
