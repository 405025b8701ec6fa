"""What the simulator's endpoints count: a constant-size latency histogram of the HIL link
(:class:`LatencyRecord`) and the received / dropped counters of one endpoint
(:class:`LinkCounters`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["LatencyRecord", "LinkCounters", "fmt_counters"]


class LatencyRecord:
    """Histogram of wall-clock latencies: 1 us bins up to ``max_s`` (constant memory however
    long the flight), a count of the ones above, and the exact maximum."""

    __slots__ = ("counts", "n", "over", "max_s", "sum_s", "_bins")

    def __init__(self, max_s: float = 0.02):
        self._bins = int(round(max_s * 1e6))
        self.counts = [0] * self._bins
        self.n = 0
        self.over = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def add(self, dt_s: float) -> None:
        k = int(dt_s * 1e6)
        if k < self._bins:
            self.counts[k if k > 0 else 0] += 1
        else:
            self.over += 1
        self.n += 1
        self.sum_s += dt_s
        if dt_s > self.max_s:
            self.max_s = dt_s

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile in s (upper edge of its 1 us bin; ``inf`` when it lies above
        the histogram's range, ``nan`` when empty)."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.n))
        seen = 0
        for k, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return (k + 1) * 1e-6
        return math.inf

    def summary(self) -> dict[str, float]:
        """n, mean, p50, p90, p99, p99.9 and max, in s (n a count)."""
        out: dict[str, float] = {"n": self.n,
                                 "mean": self.sum_s / self.n if self.n else math.nan}
        for q in (50.0, 90.0, 99.0, 99.9):
            out[f"p{q:g}"] = self.percentile(q)
        out["max"] = self.max_s if self.n else math.nan
        return out

    def describe(self) -> str:
        d = self.summary()
        if not d["n"]:
            return "n=0 (no frame was answered)"
        parts = [f"n={d['n']}"] + [
            f"{k}={v * 1e6:.0f}us" if math.isfinite(v) or math.isnan(v) else f"{k}=>{self._bins}us"
            for k, v in d.items() if k != "n"]
        return " ".join(parts)



@dataclass(slots=True)
class LinkCounters:
    """What one endpoint received and dropped (all counts since start)."""
    datagrams: int = 0
    messages: int = 0  # well-formed MAVLink messages decoded
    malformed: int = 0  # datagrams (or their tails) that are not MAVLink framing
    bad_crc: int = 0
    unknown_msgid: int = 0
    foreign: int = 0  # valid messages from an address that is not the autopilot (HIL link)
    stale: int = 0  # actuator answers that do not match the outstanding frame
    bad_controls: int = 0  # actuator answers with non-finite controls
    clipped_controls: int = 0  # actuator answers with a motor command outside [0, 1] (clipped)
    unauthenticated: int = 0  # unsigned, badly signed or replayed messages (signing on)
    wrong_target: int = 0  # messages addressed to another system (sim-control)
    resends: int = 0  # frames sent again after a timeout
    tx_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def dropped(self) -> int:
        return self.malformed + self.bad_crc + self.unknown_msgid + self.unauthenticated



def fmt_counters(c: LinkCounters) -> str:
    return " ".join(f"{k}={v}" for k, v in c.as_dict().items())
