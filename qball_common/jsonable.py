"""Strict JSON of result tables: NaN and inf become null, numpy scalars plain Python numbers.

Every summary and table the project writes (``table.json``, ``summary.json``) goes through
:func:`jsonable`, so they load with any strict JSON parser (``allow_nan=False``).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["jsonable", "write_json"]


def jsonable(obj):
    """NaN/inf -> None, numpy scalars -> Python (summary.json stays strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json(obj, path: Path) -> None:
    """``obj`` as strict, indented JSON with a final newline."""
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        json.dump(jsonable(obj), f, indent=2, allow_nan=False)
        f.write("\n")
