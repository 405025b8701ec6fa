"""Child processes of a process, on Linux (``/proc``): what tests and benchmarks use to find the
flight processes a campaign worker started."""
from __future__ import annotations

from pathlib import Path

__all__ = ["children"]


def children(pid: int) -> list[int]:
    """Child processes of ``pid``, of any of its threads (Linux lists children per thread: a
    flight process is started by a worker thread). Empty where ``/proc`` has no such list."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out
