"""Which action of the predicted chunks runs at each step: the execution strategies every closed loop
shares (eval's, and DAgger's collection, so the states it visits are the ones eval visits).

``chunk`` = the 4 actions predicted from the observation at step t, ``A_t``:

- ``first``: replan every step, execute ``A_t[0]``;
- ``chunk``: execute all of ``A_t`` (up to a STOP), then predict again;
- ``chain``: the paper's look-ahead chaining (supplement, "Action Chaining"): step 0 executes ``A_0[0]``,
  step t >= 1 executes ``A_{t-1}[1]``, the second action of the chunk predicted from the previous
  observation; the model still runs on every observation.
"""

from __future__ import annotations

from typing import Literal

Strategy = Literal["first", "chunk", "chain"]
STRATEGIES = ("first", "chunk", "chain")


class ChunkExecutor:
    """Which action a strategy executes at each step, from the chunks predicted so far."""

    def __init__(self, strategy: Strategy) -> None:
        self.strategy = strategy
        self.pending: list[int] = []
        self.previous: list[int] | None = None

    @property
    def wants_query(self) -> bool:
        """Whether the agent is asked at this step (``chunk`` asks only once its chunk is used up)."""
        return self.strategy != "chunk" or not self.pending

    def action(self, chunk: list[int] | None) -> int:
        """The action of this step, given the chunk predicted at it (None: not asked)."""
        if self.strategy == "chunk":
            if chunk is not None:
                self.pending = list(chunk)
            return self.pending.pop(0)
        assert chunk is not None  # first and chain ask every step
        if self.strategy == "first":
            return chunk[0]
        action = chunk[0] if self.previous is None else self.previous[1]
        self.previous = chunk
        return action
