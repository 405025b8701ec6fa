"""How the messages of every process count things: ``counted(1, "item")`` is
"1 item", ``counted(3, "item")`` "3 items" (no "1 items" in anything an operator reads)."""
from __future__ import annotations

__all__ = ["counted"]


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun``, the noun in the plural (``plural``, or ``noun + "s"``) unless
    ``n`` is 1."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"
