"""A campaign's grid: what it flies (controllers x wind levels x gust settings x seeds x
parameter sweeps), its expansion into flights and every flight's identity (:func:`flight_id`).
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from qball_common.controllers import CONTROLLERS, check_controller_spec, is_external
from qball_common.frames import direction_to_deg_from_compass_from

__all__ = ["BUILTIN_GRIDS", "CONTROLLERS", "ESTIMATORS", "GUST_FIELDS", "MAX_DURATION_S", "WINDS",
           "cell_label", "cell_of", "code_changes", "code_record", "controller_code",
           "controller_file", "expand", "flight_id", "Grid", "grid_from_dict", "GridError",
           "is_plain", "load_grid", "record_codes", "validate_grid"]

WINDS = ("none", "weak", "strong")
ESTIMATORS = ("observer", "truth")
GUST_FIELDS = ("start_s", "peak_m_s", "direction_to_deg", "rise_s", "hold_s")
#: Longest flight a campaign flies, sim s (``--duration``, a grid's ``duration_s``, a sweep of
#: ``duration_s``): a flight keeps its whole log in memory, about 0.45 GB at 600 s (default
#: 1 kHz physics; the paper's 35 s flight: 0.18 GB), and flies in about 15 s on one core.
MAX_DURATION_S = 600.0
#: The simulator's seed is each flight's seed (``seeds``, ``seed_start``): a sweep may not set it.
SEED_SWEEP_KEY = "sim.sim.seed"


@dataclass(frozen=True)
class Grid:
    """What a campaign flies: the Cartesian product of every list, times seeds.

    ``gusts``: name -> None (no gust) or a gust table (``start_s``, ``peak_m_s``,
    ``direction_to_deg``, ``rise_s``, ``hold_s``; sim time, m/s, deg toward, s).
    ``sweep``: key -> values; keys ``gain.NAME`` (a controller parameter of
    :mod:`autopilot.control.params`), ``sim.SECTION.FIELD`` (a simulator config field, e.g.
    ``sim.payload.mass_kg``), or ``swing_control`` / ``onset_s`` / ``estimator`` /
    ``duration_s``; every combination of the sweep values is one parameter set.
    ``swing_compare``: also fly rbf without swing control in every wind and gust setting (the
    extra flights of ``qball-experiment paper``'s Fig. 13 comparison).
    ``codes``: the code each controller's flights fly (controller -> :func:`controller_code`)
    as a ``run`` stored it (:func:`code_record`), or None: the current files'. Not part of
    the grid (nor of :meth:`to_dict`, equality or the campaign's name): it only says which
    flights of the grid a database's campaign holds.
    """
    controllers: tuple[str, ...] = CONTROLLERS
    wind: tuple[str, ...] = ("weak", "strong")
    seeds: int = 100
    seed_start: int = 0
    gusts: tuple[tuple[str, dict | None], ...] = (("none", None),)
    sweep: tuple[tuple[str, tuple], ...] = ()
    swing_control: bool = True
    onset_s: float = 0.0
    estimator: str = "observer"
    duration_s: float = 35.0
    swing_compare: bool = False
    codes: tuple[tuple[str, str], ...] | None = field(default=None, compare=False, repr=False)

    def with_codes(self, codes: dict[str, str] | None) -> "Grid":
        """This grid, its flights those of ``codes`` (controller -> code; None: the current
        files')."""
        return Grid(**{**self.__dict__,
                       "codes": None if codes is None else tuple(sorted(codes.items()))})

    def to_dict(self) -> dict:
        return {"controllers": list(self.controllers), "wind": list(self.wind),
                "seeds": self.seeds, "seed_start": self.seed_start,
                "gusts": {n: g for n, g in self.gusts},
                "sweep": {k: list(v) for k, v in self.sweep},
                "swing_control": self.swing_control, "onset_s": self.onset_s,
                "estimator": self.estimator, "duration_s": self.duration_s,
                "swing_compare": self.swing_compare}

    @property
    def n_cells(self) -> int:
        variants = len(self.controllers) + (1 if self.swing_compare and "rbf" in
                                            self.controllers else 0)
        n = variants * len(self.wind) * len(self.gusts)
        for _, v in self.sweep:
            n *= len(v)
        return n

    @property
    def n_flights(self) -> int:
        return self.n_cells * self.seeds


class GridError(ValueError):
    """A grid that cannot be flown; the message names the entry."""


def _controller_names(value) -> tuple[str, ...]:
    """The grid's controllers: built-in names and the user's own ``module:Name`` (their
    import is checked by :func:`validate_grid`)."""
    if isinstance(value, (list, tuple)):
        value = [v.strip() if isinstance(v, str) else v for v in value]
    names = _names(value, None, "controllers")
    for v in names:
        try:
            if not isinstance(v, str):
                raise ValueError(v)
            check_controller_spec(v)
        except ValueError:
            raise GridError(f"controllers: unknown {v!r} (choose from {', '.join(CONTROLLERS)} "
                            "or module:Name)") from None
    return names


def _names(value, valid: Sequence[str] | None, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not value:
        raise GridError(f"{what}: give a non-empty list of {', '.join(valid or CONTROLLERS)}")
    out = []
    for v in value:
        if valid is not None and v not in valid:
            raise GridError(f"{what}: unknown {v!r} (choose from {', '.join(valid)})")
        if v not in out:
            out.append(v)
    return tuple(out)


def _gust(name: str, g) -> dict | None:
    if g is None or g == {} or g == "none":
        return None
    if not isinstance(g, dict):
        raise GridError(f"gusts.{name} must be a table of {', '.join(GUST_FIELDS)}")
    out = {"start_s": 20.0, "peak_m_s": 3.0, "direction_to_deg": 90.0, "rise_s": 0.5,
           "hold_s": 1.0}
    if "direction_from_deg" in g and "direction_to_deg" in g:
        raise GridError(f"gusts.{name}: give direction_from_deg (compass, where the wind comes "
                        f"from) or direction_to_deg, not both")
    for k, v in g.items():
        if k not in GUST_FIELDS and k != "direction_from_deg":
            raise GridError(f"gusts.{name}.{k}: unknown (known: {', '.join(GUST_FIELDS)}, "
                            f"direction_from_deg)")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise GridError(f"gusts.{name}.{k} must be a finite number, got {v!r}")
        if k == "direction_from_deg":  # the users' convention (README "Conventions")
            out["direction_to_deg"] = direction_to_deg_from_compass_from(float(v))
        else:
            out[k] = float(v)
    return out


def _duration(what: str, v) -> float:
    """A flight length, sim s: a number in (0, :data:`MAX_DURATION_S`]."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or not 0 < v <= MAX_DURATION_S:
        raise GridError(f"{what} must be a number > 0 and <= {MAX_DURATION_S:g} (sim s; a "
                        f"flight keeps its log in memory), got {v!r}")
    return float(v)


def _sweep_key(key: str) -> str:
    parts = key.split(".")
    if key == SEED_SWEEP_KEY:  # it would override every flight's seed: n identical "seeds"
        raise GridError(f"sweep key {key!r} sets the simulator's seed, which is each flight's "
                        f"seed: use --seeds N / --seed-start S (in a grid file: seeds, "
                        f"seed_start) instead")
    if key in ("swing_control", "onset_s", "estimator", "duration_s"):
        return key
    if len(parts) == 2 and parts[0] == "gain" and parts[1]:
        return key
    if len(parts) == 3 and parts[0] == "sim" and all(parts[1:]):
        return key
    raise GridError(f"sweep key {key!r}: use gain.NAME, sim.SECTION.FIELD, swing_control, "
                    f"onset_s, estimator or duration_s")


def grid_from_dict(d: dict) -> Grid:
    """A :class:`Grid` from a parsed TOML/JSON table (keys as :meth:`Grid.to_dict`)."""
    known = set(Grid().to_dict())
    for k in d:
        if k not in known and k != "name":
            raise GridError(f"unknown grid key {k!r} (known: {', '.join(sorted(known))})")
    g = Grid()
    kw: dict = {}
    if "controllers" in d:
        kw["controllers"] = _controller_names(d["controllers"])
    if "wind" in d:
        kw["wind"] = _names(d["wind"], WINDS, "wind")
    for k in ("seeds", "seed_start"):
        if k in d:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if k == "seeds" else 0):
                raise GridError(f"{k} must be an integer >= {1 if k == 'seeds' else 0}, got {v!r}")
            kw[k] = v
    if "gusts" in d:
        gs = d["gusts"]
        if isinstance(gs, list):  # [[gusts]] array of tables with a name each
            gs = {str(x.pop("name", f"g{i}")) if isinstance(x, dict) else f"g{i}": x
                  for i, x in enumerate(gs)}
        if not isinstance(gs, dict) or not gs:
            raise GridError("gusts must be a table of named gust settings (an empty table "
                            "[gusts.none] means no gust)")
        kw["gusts"] = tuple((str(n), _gust(str(n), v)) for n, v in gs.items())
    if "sweep" in d:
        sw = d["sweep"]
        if not isinstance(sw, dict):
            raise GridError("sweep must be a table of key = [values]")
        items = []
        for k, v in sw.items():
            vals = tuple(v) if isinstance(v, (list, tuple)) else (v,)
            if not vals:
                raise GridError(f"sweep.{k}: give at least one value")
            items.append((_sweep_key(k), vals))
        kw["sweep"] = tuple(items)
    for k in ("swing_control", "swing_compare"):
        if k in d:
            if not isinstance(d[k], bool):
                raise GridError(f"{k} must be true or false")
            kw[k] = d[k]
    if "onset_s" in d:
        v = d["onset_s"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < 0:
            raise GridError(f"onset_s must be a number >= 0, got {v!r}")
        kw["onset_s"] = float(v)
    if "duration_s" in d:
        kw["duration_s"] = _duration("duration_s", d["duration_s"])
    if "estimator" in d:
        kw["estimator"] = _names([d["estimator"]], ESTIMATORS, "estimator")[0]
    return Grid(**{**g.__dict__, **kw})


#: Built-in grids: ``paper`` is the paper's comparison (Bks / Adp / RBF-IBKS, weak and strong
#: wind, 100 seeds per cell = 600 flights).
BUILTIN_GRIDS = {"paper": {"controllers": list(CONTROLLERS), "wind": ["weak", "strong"],
                           "seeds": 100}}


def load_grid(spec: str) -> Grid:
    """``paper`` (built in) or a TOML / JSON file::

        controllers = ["bks", "adp", "rbf"]
        wind = ["weak", "strong"]
        seeds = 20
        [gusts.none]
        [gusts.side]
        start_s = 20.0
        peak_m_s = 3.0
        direction_to_deg = 90.0
        [sweep]
        "gain.RBF_LAMBDA" = [1.0, 2.0, 4.0]
        "sim.payload.mass_kg" = [0.2, 0.3]
    """
    if spec in BUILTIN_GRIDS:
        return grid_from_dict(json.loads(json.dumps(BUILTIN_GRIDS[spec])))
    path = Path(spec)
    if not path.is_file():
        raise GridError(f"--grid {spec!r}: neither a built-in grid ({', '.join(BUILTIN_GRIDS)}) "
                        f"nor a file")
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            try:
                import tomllib
            except ImportError:  # Python 3.10: the same parser as the tomli package
                import tomli as tomllib
            data = tomllib.loads(text)
    except Exception as exc:  # noqa: BLE001 - TOML/JSON syntax error
        raise GridError(f"{path}: {exc}") from None
    if not isinstance(data, dict):
        raise GridError(f"{path}: expected a table at the top level")
    return grid_from_dict(data)


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _apply_sweep(spec: dict, key: str, value) -> None:
    parts = key.split(".")
    if parts[0] == "gain":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise GridError(f"sweep {key}: values must be numbers, got {value!r}")
        spec["gains"][parts[1]] = float(value)
    elif parts[0] == "sim":
        spec["sim"].setdefault(parts[1], {})[parts[2]] = value
    elif key == "swing_control":
        if not isinstance(value, bool):
            raise GridError(f"sweep swing_control: values must be true/false, got {value!r}")
        spec[key] = value
    elif key == "estimator":
        spec[key] = _names([value], ESTIMATORS, "sweep estimator")[0]
    elif key == "duration_s":
        spec[key] = _duration("sweep duration_s", value)
    else:
        spec[key] = float(value)


def expand(grid: Grid) -> Iterator[dict]:
    """Every job spec of the grid, seed-major (so partial results cover every cell)."""
    keys = [k for k, _ in grid.sweep]
    combos = list(itertools.product(*[v for _, v in grid.sweep])) or [()]
    cells = []
    variants = [(c, grid.swing_control) for c in grid.controllers]
    if grid.swing_compare and "rbf" in grid.controllers:
        variants.append(("rbf", False))
    stored = dict(grid.codes or ())
    codes = {c: stored.get(c) or controller_code(c) for c, _ in variants}
    for c, swing in variants:
        for w in grid.wind:
            for gname, gust in grid.gusts:
                for combo in combos:
                    spec = {"controller": c, "wind": w, "gust_name": gname, "gust": gust,
                            "swing_control": swing, "onset_s": grid.onset_s,
                            "estimator": grid.estimator, "duration_s": grid.duration_s,
                            "gains": {}, "sim": {}, "code": codes[c]}
                    for k, v in zip(keys, combo, strict=True):
                        _apply_sweep(spec, k, v)
                    cells.append(spec)
    for seed in range(grid.seed_start, grid.seed_start + grid.seeds):
        for cell in cells:
            yield {**cell, "seed": seed}


def controller_file(controller: str) -> str | None:
    """The absolute path of the module file of a controller of the user's own, found as the
    flight finds it (:func:`autopilot.control.external.controller_file`), or None (a built-in,
    or no file to be found from here)."""
    if not is_external(controller):
        return None
    from qball_flights.inprocess_api import controller_file as find

    return find(controller)


def _read(path: str | None) -> bytes | None:
    """The bytes of the file at ``path``; None for None or a file that cannot be read."""
    try:
        return None if path is None else Path(path).read_bytes()
    except OSError:
        return None


def _code(kernels: str, source: bytes | None, external: bool) -> str:
    h = hashlib.sha256(kernels.encode())
    if external:
        h.update(source or b"(no module file)")  # as before: the ids of stored flights
    return h.hexdigest()[:12]


def controller_code(controller: str, path: str | None = None) -> str:
    """What the code of a flight with ``controller`` is, for its identity: the SHA-256 (12 hex)
    of the project's kernel sources (the built-ins, and the estimator and attitude loop every
    controller flies with), and for a controller of the user's own also of its module file
    (``path``, default :func:`controller_file`; an edit of either is another flight: its
    result is not reused)."""
    from qball_common.jit_cache import source_digest

    external = is_external(controller)
    source = _read(path or controller_file(controller)) if external else None
    return _code(source_digest(), source, external)


def code_record(controllers) -> dict:
    """What the flights of ``controllers`` fly now, as a ``run`` stores it with its campaign:
    ``{"kernels": the kernel sources' digest, "controllers": {name: {"code":
    controller_code, "file": its module file (absolute) or None, "sha256": of that file}}}``.
    ``status`` and ``report`` take the campaign's flights from it (not from the files as they
    are then, nor from the working directory they run in) and compare it with the files
    (:func:`code_changes`)."""
    from qball_common.jit_cache import source_digest

    kernels = source_digest()
    out: dict = {"kernels": kernels, "controllers": {}}
    for c in dict.fromkeys(controllers):
        external = is_external(c)
        path = controller_file(c) if external else None
        source = _read(path) if external else None
        out["controllers"][c] = {
            "code": _code(kernels, source, external), "file": path,
            "sha256": None if source is None else hashlib.sha256(source).hexdigest()}
    return out


def record_codes(record: dict | None) -> dict[str, str] | None:
    """controller -> code of a :func:`code_record` (None for None)."""
    if not record:
        return None
    return {c: v["code"] for c, v in record.get("controllers", {}).items()}


def code_changes(record: dict | None) -> list[str]:
    """How the code a campaign's stored flights flew (its :func:`code_record`) differs from the
    files as they are now, one phrase each (empty: the same code). A controller's module file
    is read where the run found it, whatever the working directory."""
    if not record:
        return []
    from qball_common.jit_cache import source_digest

    out = []
    if record.get("kernels") != source_digest():
        out.append("the project's kernel sources changed since (every controller's flights)")
    for c, v in record.get("controllers", {}).items():
        if not is_external(c):
            continue
        path = v.get("file")
        if path is None:
            out.append(f"{c}: its module file was not found when it flew")
            continue
        source = _read(path)
        if source is None:
            out.append(f"{c}: its module file {path} is gone")
        elif hashlib.sha256(source).hexdigest() != v.get("sha256"):
            out.append(f"{c}: its module file {path} changed since")
    return out


def flight_id(spec: dict) -> str:
    """Identity of a flight: ``CONTROLLER-WIND-sSEED-HASH``, the hash over everything else
    that defines the flight (gust, sweep values, swing control, onset, estimator, duration,
    the code it flies, :func:`controller_code`; not its labels), so two campaigns that contain
    the same flight share its result."""
    rest = {k: v for k, v in spec.items()
            if k not in ("gust_name", "controller", "wind", "seed")}
    h = hashlib.sha256(_canonical(rest).encode()).hexdigest()[:12]
    return f"{spec['controller']}-{spec['wind']}-s{int(spec['seed'])}-{h}"


def cell_of(spec: dict) -> dict:
    return {k: v for k, v in spec.items() if k != "seed"}


def cell_label(spec: dict) -> str:
    """``rbf/strong``, plus ``gust=NAME`` and every non-default setting: a cell's name."""
    parts = [spec["controller"], spec["wind"]]
    if spec.get("gust_name", "none") != "none":
        parts.append(f"gust={spec['gust_name']}")
    if not spec.get("swing_control", True):
        parts.append("noswing")
    for k, d in (("onset_s", 0.0), ("estimator", "observer"), ("duration_s", 35.0)):
        if spec.get(k, d) != d:
            parts.append(f"{k}={spec[k]:g}" if isinstance(spec[k], float) else f"{k}={spec[k]}")
    for k, v in sorted(spec.get("gains", {}).items()):
        parts.append(f"{k}={v:g}")
    for sec, vals in sorted(spec.get("sim", {}).items()):
        for k, v in sorted(vals.items()):
            parts.append(f"{sec}.{k}={v:g}" if isinstance(v, (int, float)) else f"{sec}.{k}={v}")
    return "/".join(parts)


def is_plain(spec: dict, grid: Grid) -> bool:
    """The paper's scenario (no gust, no parameter change, the paper's 35 s, the grid's
    onset and estimator): ``qball-experiment paper``'s table and figures apply."""
    return (spec.get("gust") is None and not spec.get("gains") and not spec.get("sim")
            and spec.get("onset_s", 0.0) == grid.onset_s
            and spec.get("estimator", "observer") == grid.estimator
            and spec.get("duration_s", 35.0) == 35.0)


def validate_grid(grid: Grid) -> None:
    """Build every cell's gains and simulator config once: GridError names a bad entry."""
    from qball_flights.inprocess_api import (ConfigError, controller_gains,
                                             load_problem_elsewhere, paper_config)

    for c in grid.controllers:
        # in a Python process of its own: the check's instance (its __init__, a thread it
        # starts) stays out of the campaign's client, which flies nothing itself
        why = load_problem_elsewhere(c)
        if why is not None:
            raise GridError(f"controllers: {why}")
    seen = set()
    # expand() is seed-major: the first seed has every cell
    for spec in itertools.islice(expand(grid), grid.n_cells):
        key = _canonical(cell_of(spec))
        if key in seen:
            continue
        seen.add(key)
        try:
            controller_gains(spec["controller"], **spec["gains"])
        except (KeyError, ValueError) as exc:
            raise GridError(f"cell {cell_label(spec)}: {exc}") from None
        try:
            paper_config(spec["wind"], 0, **_sim_overrides(spec))
        except (ConfigError, ValueError, TypeError) as exc:
            raise GridError(f"cell {cell_label(spec)}: {exc}") from None


def _sim_overrides(spec: dict) -> dict:
    sim = {sec: dict(vals) for sec, vals in spec.get("sim", {}).items()}
    if spec.get("gust") is not None:
        sim.setdefault("wind", {})["gusts"] = [dict(spec["gust"])]
    return sim
