"""``qball-gcs param``: the vehicle's parameters over the MAVLink parameter protocol.

* ``list [GLOB ...]``: PARAM_REQUEST_LIST, every parameter (or those whose name matches one of
  the shell-style patterns, case-insensitive) as ``NAME value`` lines in the vehicle's order;
* ``get NAME ...``: PARAM_REQUEST_READ of each;
* ``set NAME VALUE [NAME VALUE ...]``: every name read first (one the vehicle lacks: nothing
  is set), then PARAM_SET of each, confirmed by its PARAM_VALUE echo; a refusal (PARAM_ERROR,
  the echo of the kept value, the vehicle's STATUSTEXT reason) is an error naming the
  parameter;
* ``save FILE``: every parameter into a file ``qball-autopilot --params`` and ``param load``
  read (:mod:`qball_common.paramfile`: TOML for ``.toml``, ``NAME value`` lines otherwise);
* ``load FILE``: the file's parameters set one by one. The file is read and every name is
  checked against the vehicle's list before anything is sent, so a typo changes nothing; the
  values are the vehicle's to refuse, each refusal is listed and the command exits 1.

A name the vehicle lacks, given on the command line (``get``, ``set``) or in the file
(``load``), is bad input (exit code 2, nothing set). Parameter ids are case-sensitive, so a
name is never changed, but the error suggests the vehicle's own spelling: the name in upper
case when the vehicle has it, else (``load``, which has the vehicle's list) its closest name.

Integer parameters (MAV_PARAM_TYPE_INT32 and the other integer types) are printed as integers,
REAL32 ones with the 7 significant digits a float32 holds.
"""
from __future__ import annotations

import difflib
import fnmatch
import math
import struct
from pathlib import Path
from typing import Callable

from qball_common.mavparam import INT_FORMATS
from qball_common.paramfile import read_param_file, write_param_file

from gcs_tools.mavclient import (Connection, GcsError, InputError, LinkTimeout, NoSuchParam,
                                 ParamRejected, param_number, param_read_message, param_set,
                                 param_table, same_param_value)
from qball_common.wording import counted

__all__ = ["format_value", "cmd_param", "spelling_hint"]


def format_value(value: float, param_type: int) -> str:
    """A parameter's value as the commands print and save it."""
    if param_type in INT_FORMATS and math.isfinite(value) and value == int(value):
        return str(int(value))
    return f"{value:.7g}"


def _rows(table, patterns: list[str]) -> tuple[list[tuple[str, float, int]], list[str]]:
    """The rows whose name matches one of ``patterns`` (all without), and the patterns that
    match none."""
    if not patterns:
        return list(table), []
    pats = [p.upper() for p in patterns]
    rows = [r for r in table if any(fnmatch.fnmatchcase(r[0].upper(), p) for p in pats)]
    unmatched = [p for p in patterns
                 if not any(fnmatch.fnmatchcase(r[0].upper(), p.upper()) for r in table)]
    return rows, unmatched


def _print_rows(rows) -> None:
    width = max((len(name) for name, _, _ in rows), default=0)
    for name, value, ptype in rows:
        print(f"{name:<{width}}  {format_value(value, ptype)}", flush=True)


def _check_name(action: str, name: str) -> None:
    """InputError unless ``name`` can be a MAVLink parameter id (1 to 16 ASCII characters)."""
    if not name or len(name) > 16 or not name.isascii():
        raise InputError(f"param {action}: {name!r} is not a parameter name (1 to 16 "
                         f"characters, ASCII)")


def _set_pairs(args) -> list[tuple[str, float]]:
    words = args.pairs
    if len(words) % 2:
        raise InputError(f"param set: expected NAME VALUE pairs, got "
                         f"{counted(len(words), 'word')}: {' '.join(words)}")
    out = []
    for name, text in zip(words[0::2], words[1::2]):
        _check_name("set", name)
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"param set: {name}: expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise InputError(f"param set: {name}: expected a finite number, got {text!r}")
        out.append((name, value))
    return out


def spelling_hint(name: str, names=None, conn: Connection | None = None) -> str:
    """``"did you mean NAME?"`` for a ``name`` the vehicle lacks, or "". The same name in
    upper case comes first: looked up in ``names`` (the vehicle's list) when given, else read
    from the vehicle through ``conn`` (one PARAM_REQUEST_READ, not the whole list); with the
    list at hand, its closest name otherwise (if one is close)."""
    upper = name.upper()
    if upper != name:
        if names is not None:
            if upper in names:
                return f"did you mean {upper}?"
        elif conn is not None:
            try:
                param_read_message(conn, upper, retries=1)
                return f"did you mean {upper}?"
            except (NoSuchParam, LinkTimeout):
                pass
    if names is None:
        return ""
    close = difflib.get_close_matches(upper, list(names), n=1, cutoff=0.75)
    return f"did you mean {close[0]}?" if close else ""


def _read_known(conn: Connection, action: str, name: str):
    """The PARAM_VALUE of ``name``; InputError (bad input, exit 2) with a spelling hint when
    the vehicle has no such parameter."""
    try:
        return param_read_message(conn, name)
    except NoSuchParam as exc:
        hint = spelling_hint(name, conn=conn)
        raise InputError(f"param {action}: {exc}"
                         + (", nothing was set" if action == "set" else "")
                         + (f": {hint}" if hint else "")) from None


def cmd_param(args, open_vehicle: Callable[[], Connection], say: Callable[[str], None]) -> int:
    """Run ``qball-gcs param ACTION`` (module doc); ``open_vehicle()`` connects to the
    vehicle, ``say`` prints unless --quiet."""
    action = args.param_command
    if action == "set":
        pairs = _set_pairs(args)  # bad input fails here, before connecting
    elif action == "get":
        for name in args.names:
            _check_name("get", name)
    elif action == "load":
        try:
            entries = read_param_file(args.file)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        if not entries:
            raise InputError(f"{args.file}: no parameters in it")
        for where, name, value in entries:
            if isinstance(value, str):
                raise InputError(f"{where}: {name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise InputError(f"{where}: {name}: expected a finite number, got {value!r}")
    elif action == "save":
        out = Path(args.file)
        if out.is_dir():
            raise InputError(f"{out}: is a directory")
        if not out.parent.is_dir():
            raise InputError(f"{out.parent}: no such directory")
    with open_vehicle() as conn:
        if action == "list":
            table = param_table(conn, timeout_s=args.list_timeout)
            rows, unmatched = _rows(table, args.patterns)
            _print_rows(rows)
            if unmatched:
                raise GcsError(f"no parameter matches {', '.join(unmatched)} ({len(table)} on "
                               f"the vehicle; 'qball-gcs param list' shows them)")
            return 0
        if action == "get":
            for name in args.names:
                m = _read_known(conn, "get", name)
                print(f"{name}  {format_value(param_number(m), int(m.param_type))}",
                      flush=True)
            return 0
        if action == "save":
            table = param_table(conn, timeout_s=args.list_timeout)
            write_param_file(out, [(name, format_value(v, t), "") for name, v, t in table],
                             f"parameters of system {conn.target_system} (qball-gcs param save)")
            say(f"saved {counted(len(table), 'parameter')} of system {conn.target_system} to {out}")
            return 0
        if action == "load":
            current = {name: v for name, v, _ in param_table(conn, timeout_s=args.list_timeout)}
            unknown = []
            for where, name, _ in entries:
                if name not in current:
                    hint = spelling_hint(name, current)
                    unknown.append(f"{where}: {name}" + (f" ({hint})" if hint else ""))
            if unknown:
                raise InputError(f"{args.file}: no such parameter on system "
                                 f"{conn.target_system}: {'; '.join(unknown[:5])}"
                                 f"{'; ...' if len(unknown) > 5 else ''} (nothing was set)")
            # what the file changes (a value equal to the vehicle's, float32 rounding aside,
            # is not sent again)
            pairs = [(name, float(value)) for _, name, value in entries
                     if not same_param_value(current[name], _f32(float(value)))]
            kept = len(entries) - len(pairs)
        else:  # set: every name must exist before any value is sent (nothing set otherwise)
            current = {}
            for name, _ in pairs:
                if name not in current:
                    current[name] = param_number(_read_known(conn, "set", name))
        refused = []
        for name, value in pairs:
            try:
                got = param_set(conn, name, value)
            except ParamRejected as exc:
                refused.append(str(exc))
                continue
            say(f"{name} = {got:.7g}" if action == "set"
                else f"{name}: {current[name]:.7g} -> {got:.7g}")
        if refused:
            for text in refused:
                print(f"refused: {text}", flush=True)
            done = len(pairs) - len(refused)
            raise GcsError(f"{len(refused)} of {counted(len(pairs), 'parameter')} refused; "
                           + (f"the other {done} set" if done else "none set"))
        if action == "load":
            say(f"{args.file}: {counted(len(entries), 'parameter')}, {len(pairs)} changed, {kept} "
                f"already so")
        return 0


def _f32(v: float) -> float:
    """``v`` rounded to float32, as it travels in PARAM_SET."""
    return struct.unpack("<f", struct.pack("<f", v))[0]
