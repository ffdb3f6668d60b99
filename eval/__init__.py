"""Closed-loop evaluation (``pipeline run eval``), VLN-CE metrics, baseline policies, offline scoring,
top-down maps and the latency bench. See docs/eval.md."""
