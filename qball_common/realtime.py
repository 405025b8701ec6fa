"""Scheduling priority for the lockstep processes (``--realtime`` of qball-sitl/-autopilot).

In lockstep each HIL step is a round trip between two processes: every step waits for two
wake-ups. On a busy machine a woken process may wait a scheduler slice (milliseconds) behind
other work, which is what limits the lockstep rate and the sensor-to-actuator latency tail.
A real-time policy removes that wait, as PX4's POSIX build schedules its tasks with SCHED_FIFO
when it may. Opt-in: it needs the privilege (root or CAP_SYS_NICE, or an RLIMIT_RTPRIO /
RLIMIT_NICE that allows it); without it the process says so and runs at normal priority.
Neither process busy-waits, so a real-time pair cannot starve the machine: each blocks while
the other computes (and Linux throttles real-time tasks to 95 % of each second anyway).
"""
from __future__ import annotations

import os

#: SCHED_FIFO priority: above ordinary tasks, well below the kernel's own (50+) threads
FIFO_PRIORITY = 10
#: the nice value tried when SCHED_FIFO is not allowed
NICE = -10


def raise_priority(policy: str = "fifo") -> str:
    """Raise this process's scheduling priority; returns what was achieved, for the log.

    ``policy``: "fifo" (SCHED_FIFO, else fall back to nice) or "nice" (nice only)."""
    if policy not in ("fifo", "nice"):
        raise ValueError(f"policy must be 'fifo' or 'nice', got {policy!r}")
    why = []
    if policy == "fifo" and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            return f"SCHED_FIFO priority {FIFO_PRIORITY}"
        except (PermissionError, OSError) as exc:
            why.append(f"SCHED_FIFO: {exc.strerror or exc}")
    try:
        before = os.nice(0)
        if before > NICE:
            os.nice(NICE - before)
        return f"nice {os.nice(0)}" + (f" ({'; '.join(why)})" if why else "")
    except (PermissionError, OSError) as exc:
        why.append(f"nice: {exc.strerror or exc}")
    return "normal priority (" + "; ".join(why) + ")"
