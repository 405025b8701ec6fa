"""How the messages of every process count things: ``counted(1, "item")`` is
"1 item", ``counted(3, "item")`` "3 items" (no "1 items" in anything an operator reads);
and how a child process ended: ``exited(1)`` is "exited with code 1", ``exited(-9)`` "was
killed by SIGKILL (exit code -9)"."""
from __future__ import annotations

import signal

__all__ = ["counted", "exited"]


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun``, the noun in the plural (``plural``, or ``noun + "s"``) unless
    ``n`` is 1."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"


def exited(code: int | None) -> str:
    """How a child process ended, from its return code (``subprocess.Popen.returncode``: a
    negative code is the signal that ended it): "exited with code 1", "was killed by SIGKILL
    (exit code -9)"; "is still running" for ``None``."""
    if code is None:
        return "is still running"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name} (exit code {code})"
    return f"exited with code {code}"
