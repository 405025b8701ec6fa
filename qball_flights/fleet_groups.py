"""How the vehicles of a shared fleet are spread over process groups.

A fleet of ``count`` vehicles in shared processes runs as ``groups`` groups of consecutive
vehicles; each group is one ``qball-sitl-fleet`` serving its vehicles' simulators and one
``qball-autopilot-fleet`` running their flight stacks. Each process serves its vehicles one
after the other in one event loop, so one group uses at most one core per process: on a
machine with several cores, a large fleet answers every HIL step in time only when its vehicles
are spread over several groups. A vehicle is the same vehicle in any group (its instance, ports,
system id and seed do not depend on the grouping; its truth log is byte for byte the same).

``auto`` (the default of ``qball-stack --groups`` and of the harness's ``start_fleet``) gives
one group per :data:`VEHICLES_PER_GROUP` vehicles, at most one per core.
"""
from __future__ import annotations

import math
import os

from qball_common.wording import counted

__all__ = ["VEHICLES_PER_GROUP", "auto_groups", "parse_groups", "split"]

#: vehicles per group under ``auto``: about what one simulator + autopilot process pair serves
#: in real time with a p99 HIL reply below one 4 ms period (docs/BENCHMARKS.md "Fleets")
VEHICLES_PER_GROUP = 16


def auto_groups(count: int, cores: int | None = None) -> int:
    """The ``auto`` number of groups for ``count`` vehicles on ``cores`` cores (default: this
    machine's): one per :data:`VEHICLES_PER_GROUP` vehicles, at least 1, at most ``cores``."""
    cores = cores if cores is not None else (os.cpu_count() or 1)
    return max(1, min(cores, math.ceil(count / VEHICLES_PER_GROUP), count))


def parse_groups(text: str) -> int | str:
    """``--groups`` on the command line: ``auto`` or an integer >= 1. ValueError otherwise."""
    if str(text).strip().lower() == "auto":
        return "auto"
    try:
        n = int(text)
    except (TypeError, ValueError):
        raise ValueError(f"groups must be 'auto' or an integer >= 1, got {text!r}") from None
    if n < 1:
        raise ValueError(f"groups must be 'auto' or an integer >= 1, got {text!r}")
    return n


def split(count: int, groups: int | str = "auto") -> list[tuple[int, int]]:
    """The groups of ``count`` vehicles as (first vehicle index, number of vehicles), in
    vehicle order: as equal as possible, the larger ones first. ``groups`` above ``count`` is
    an error (a group without a vehicle), as is anything but ``auto`` or an integer >= 1."""
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    g = auto_groups(count) if groups == "auto" else groups
    if isinstance(g, bool) or not isinstance(g, int) or g < 1:
        raise ValueError(f"groups must be 'auto' or an integer >= 1, got {groups!r}")
    if g > count:
        raise ValueError(f"{g} groups for {counted(count, 'vehicle')}: every group needs a "
                         f"vehicle")
    base, extra = divmod(count, g)
    out, first = [], 0
    for j in range(g):
        n = base + (1 if j < extra else 0)
        out.append((first, n))
        first += n
    return out
