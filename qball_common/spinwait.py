"""A bounded busy-wait before a blocking receive, for the unpaced lockstep.

In a ``--speed max`` lockstep each process spends most of a step blocked in ``recv`` while the
other computes; waking a blocked process costs the kernel tens of microseconds (measured on
this project's 2-core machines: a bare UDP echo does about 26,000 round trips/s with blocking
receives and 45,000-68,000 with non-blocking ones in a loop). So, when the answer is expected
within microseconds, a lockstep process first polls its socket with ``MSG_DONTWAIT`` for up to
:attr:`SpinBudget.budget_s` of wall time and blocks only when that expires.

Spinning costs a core while it lasts, and it only pays when the other process runs on another
core. On a busy machine the answer does not come within the budget; each such miss makes the
next waits block without spinning (1, 3, 7, ... up to :data:`MAX_SKIP` of them), and each hit
halves that count again, so an oversubscribed machine soon spins on few waits. What is received
and in which order is the same either way: only the wall time of the wait changes.
"""
from __future__ import annotations

import math

__all__ = ["SpinBudget", "DEFAULT_SPIN_US", "MAX_SKIP", "spin_budget_s"]

#: the default budget of an unpaced (``--speed max``) lockstep, microseconds of wall time: above
#: the p90 of the wait for the other process's answer on a quiet 2-core machine (60-90 us)
DEFAULT_SPIN_US = 200.0
#: the most waits that block without spinning after a run of misses
MAX_SKIP = 1023


def spin_budget_s(spin_s: float | None, speed: float) -> float:
    """The spin budget in seconds: ``spin_s`` when given (0 = never spin), else
    :data:`DEFAULT_SPIN_US` for an unpaced run (``speed`` inf) and 0 for a paced one (its waits
    are for the wall clock, not for the other process)."""
    if spin_s is None:
        return DEFAULT_SPIN_US * 1e-6 if math.isinf(speed) else 0.0
    return float(spin_s)


class SpinBudget:
    """Whether the next wait spins, and for how long (wall clock, seconds).

    The caller asks :meth:`take` before a wait; when it returns True it polls until the datagram
    it waits for arrives (:meth:`hit`) or :attr:`budget_s` has passed (:meth:`miss`), then
    blocks as it would have without spinning."""

    __slots__ = ("budget_s", "hits", "misses", "_skip", "_backoff")

    def __init__(self, budget_s: float = 0.0):
        if not (budget_s >= 0.0 and math.isfinite(budget_s)):
            raise ValueError(f"spin budget must be a finite number >= 0 s, got {budget_s!r}")
        self.budget_s = float(budget_s)
        self.hits = 0
        self.misses = 0
        self._skip = 0  # waits left that block without spinning
        self._backoff = 0  # the skip set by the next miss

    def take(self) -> bool:
        """Whether this wait spins (False: budget 0, or waits still to skip after a miss)."""
        if self.budget_s <= 0.0:
            return False
        if self._skip:
            self._skip -= 1
            return False
        return True

    def hit(self) -> None:
        """The awaited datagram came within the budget."""
        self.hits += 1
        self._backoff >>= 1

    def miss(self) -> None:
        """The budget passed without it: the next waits block at once."""
        self.misses += 1
        self._skip = self._backoff
        self._backoff = min(2 * self._backoff + 1, MAX_SKIP)

    def describe(self) -> str:
        """One line for the exit log."""
        if self.budget_s <= 0.0:
            return "off"
        n = self.hits + self.misses
        return (f"{self.budget_s * 1e6:g} us budget, {self.hits} of {n} spun waits answered "
                f"within it")
