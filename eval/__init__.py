"""Closed-loop evaluation (``pipeline run eval``), see docs/eval.md.

``run`` the command (every policy, the tables), ``config`` the ``[eval]`` table, ``observing`` the
simulator / grids / prompt settings from the checkpoint's spec, ``policy_eval`` one policy on one split as a
batch stage, ``worker`` the per-episode task, ``loop`` the closed loop of one episode, ``agents`` what it
drives (the checkpoint and the baselines), ``metrics`` the metric registry, summaries and tables,
``behaviour`` what a policy does, ``outputs`` episodes.parquet and the leaderboard files, ``maps`` the
top-down maps. The checkpoint API and the teacher-forced scorer are the core's
(:mod:`solnav.pipeline.policy`)."""
