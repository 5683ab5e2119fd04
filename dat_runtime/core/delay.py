"""The τ-step command channel: decisions are applied τ steps after they are made
(docs/design.md §2).

At step m the line holds the τ decisions already made but not yet applied, u(m) … u(m+τ−1).
``applied`` is u(m), the input the plant applies now (eq4-5); ``push(u(m+τ))`` stores the new
decision and moves to step m+1.  Before any decision has arrived the applied input is 0.

The line works on any array shape: one agent is ``(n,)``, the simulator's batch ``(rows, n)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["DelayLine"]


class DelayLine:
    """Ring buffer of the τ pending decisions, with their look-ahead sum kept incrementally.

    ``keep_sum=False``: the ring buffer alone (``ahead_sum`` is not available), for a user that
    keeps the sums it needs itself.
    """

    def __init__(self, tau: int, shape: tuple[int, ...], *, keep_sum: bool = True) -> None:
        if tau < 1:
            raise ValueError("a delay line needs tau >= 1")
        self.tau = tau
        self._buf = np.zeros((tau, *shape))
        # a view of each slot, made once (an agent pushes each step); [k, ...] is a view for 0-d too
        self._slots = [self._buf[k, ...] for k in range(tau)]
        self._head = 0  # slot of u(m)
        # Σ_{l=1}^{τ-1} u(m+l): what eq4-3 adds on top of x̂(m+1|m) to reach x̂(m+τ|m)
        self._ahead = np.zeros(shape) if keep_sum else None

    @property
    def applied(self) -> NDArray[np.float64]:
        """u(m): the decision made at m − τ, applied at step m (a view; do not modify)."""
        return self._slots[self._head]

    @property
    def ahead_sum(self) -> NDArray[np.float64]:
        """Σ_{l=1}^{τ-1} u(m+l) (a view; do not modify)."""
        if self._ahead is None:
            raise AttributeError("this delay line keeps no sum (keep_sum=False)")
        return self._ahead

    def pending(self) -> NDArray[np.float64]:
        """u(m), …, u(m+τ−1) in step order (a copy), shape (τ, *shape)."""
        return np.roll(self._buf, -self._head, axis=0)

    def push(self, u_new: NDArray[np.float64]) -> None:
        """Store u(m+τ) in the slot of the applied u(m) and advance to step m+1."""
        slots, slot = self._slots, self._head
        self._head = (slot + 1) % self.tau
        if self._ahead is not None and self.tau > 1:
            # the look-ahead window moves from {m+1..m+τ-1} to {m+2..m+τ}
            self._ahead -= slots[self._head]
            self._ahead += u_new
        np.copyto(slots[slot], u_new)
