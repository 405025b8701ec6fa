"""Parameter files, as ``qball-autopilot --params`` and ``qball-gcs param load|save`` read and
write them.

* ``.toml``: ``NAME = value`` pairs, at the top level or in a ``[params]`` table;
* any other name: plain text, one ``NAME value`` per line (``#`` comments, blank lines, commas
  taken as spaces). MAVProxy's ``.parm`` files are of this kind; QGC's 5-column ``.params``
  lines ``sysid compid NAME value type`` are read too.

:func:`read_param_file` only reads: the values are checked by whoever applies them (the
autopilot's parameter store, or the vehicle a ground station sends them to); a name given
twice is an error. Errors are ValueError naming the file and the line.
"""
from __future__ import annotations

from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["read_param_file", "write_param_file"]


def read_param_file(path: str | Path) -> list[tuple[str, str, object]]:
    """(where, NAME, value) of every parameter in the file, in its order: ``where`` is
    ``FILE`` (TOML) or ``FILE:LINE``; a value is a float, or the text it was when it is not a
    number (for the checker to name)."""
    path = Path(path)
    entries = _read_toml(path) if path.suffix.lower() == ".toml" else _read_plain(path)
    seen: dict[str, str] = {}
    for where, name, _ in entries:  # (TOML refuses a repeated key itself)
        if name in seen:
            raise ValueError(f"{where}: {name} is given twice (first at {seen[name]})")
        seen[name] = where
    return entries


def write_param_file(path: str | Path, rows: list[tuple[str, str, str]], title: str) -> None:
    """Write (NAME, value as text, unit) rows: TOML for ``.toml`` files (the unit as a
    comment), plain ``NAME value`` otherwise; ``title`` is the first line's comment."""
    path = Path(path)
    toml = path.suffix.lower() == ".toml"
    lines = [f"# {title}"]
    for name, value, unit in rows:
        note = f"  # {unit}" if unit else ""
        lines.append(f"{name} = {value}{note}" if toml else f"{name:<16} {value}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _read_toml(path: Path) -> list[tuple[str, str, object]]:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ValueError(f"cannot read parameter file {path}: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: not UTF-8 text ({exc.reason} at byte "
                         f"{exc.start})") from None
    except RecursionError:
        raise ValueError(f"{path}: invalid TOML: nested too deeply") from None
    table = data["params"] if isinstance(data.get("params"), dict) else data
    out = []
    for name, value in table.items():
        if isinstance(value, dict):
            raise ValueError(f"{path}: {name}: expected a number, got a table")
        if isinstance(value, bool):
            value = str(value).lower()  # refused by check(): booleans are not numbers here
        out.append((str(path), name, value))
    return out


def _read_plain(path: Path) -> list[tuple[str, str, object]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read parameter file {path}: {exc}") from exc
    out = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) == 5 and fields[0].isdigit() and fields[1].isdigit():
            fields = fields[2:4]  # QGC: sysid compid NAME value type
        if len(fields) != 2:
            raise ValueError(f"{path}:{lineno}: expected 'NAME value', got {raw.strip()!r}")
        name, text_value = fields
        try:
            value: object = float(text_value)
        except ValueError:
            value = text_value  # check() names the parameter and the bad value
        out.append((f"{path}:{lineno}", name, value))
    return out
