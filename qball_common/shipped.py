"""The files shipped with the project, found by name in a checkout and in an installed package.

Two kinds (:data:`KINDS`): the simulator configurations (``configs/*.toml``: ``paper_strong``,
``paper_weak``) and the missions (``missions/*.plan`` and ``*.waypoints``: ``paper_spiral``,
``square``, ``hover_test``). In a checkout they are next to the packages; an installed
package has them under ``<data>/share/qball-sitl/`` (``pyproject.toml``'s data-files), where
``<data>`` is the environment's prefix (a virtual environment, the system) or, after
``pip install --user``, the user's base (``python -m site --user-base``). :func:`find` looks
in that order and takes the first that has the file.

A name is a file name without a folder: ``paper_strong`` or ``paper_strong.toml``,
``paper_spiral`` (the ``.plan``; ``paper_spiral.waypoints`` for the other format). Where a
program takes a file (``--config``, ``--sim-config``, ``--mission``, a mission file argument)
a path that exists is that file, and a bare name that is no file in the working directory is
the shipped file of that name (:func:`resolve`).
"""
from __future__ import annotations

import os
import site
import sys
import sysconfig
from pathlib import Path

__all__ = ["KINDS", "PROJECT_DATA", "data_dirs", "find", "names", "resolve"]

#: the folder of an installed package's files under ``<data>/share``
PROJECT_DATA = "qball-sitl"
#: kind -> the suffixes of its files, the first one the default of a name without one
KINDS = {"configs": (".toml",), "missions": (".plan", ".waypoints")}
_CHECKOUT = Path(__file__).resolve().parents[1]
_WHAT = {"configs": "simulator configuration", "missions": "mission"}


def data_dirs(kind: str) -> list[Path]:
    """Where the files of ``kind`` may be, in the order :func:`find` looks: the checkout's
    folder, then ``share/qball-sitl/KIND`` under the environment's and the user's data
    prefixes (module doc); each once."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind of shipped file {kind!r} (known: {', '.join(KINDS)})")
    prefixes = [sysconfig.get_path("data"), sys.prefix]
    user_scheme = f"{os.name}_user"
    if user_scheme in sysconfig.get_scheme_names():
        prefixes.append(sysconfig.get_path("data", user_scheme))
    prefixes.append(site.getuserbase())
    out = [_CHECKOUT / kind]
    for prefix in prefixes:
        if prefix:
            p = Path(prefix) / "share" / PROJECT_DATA / kind
            if p not in out:
                out.append(p)
    return out


def names(kind: str) -> list[str]:
    """The shipped files of ``kind`` that are found, as names with their suffix."""
    found: set[str] = set()
    for d in data_dirs(kind):
        if d.is_dir():
            found.update(p.name for p in d.iterdir() if p.suffix in KINDS[kind])
    return sorted(found)


def find(kind: str, name: str) -> Path:
    """The shipped file ``name`` of ``kind`` (module doc). FileNotFoundError naming what is
    shipped and where it looked when there is none."""
    if os.sep in name or "/" in name:
        raise ValueError(f"{name!r} is a path, not the name of a shipped file")
    suffixes = KINDS[kind] if kind in KINDS else ()
    wanted = [name] if Path(name).suffix in suffixes else [name + s for s in suffixes[:1]]
    dirs = data_dirs(kind)
    for d in dirs:
        for w in wanted:
            p = d / w
            if p.is_file():
                return p
    have = names(kind)
    raise FileNotFoundError(f"no shipped {_WHAT[kind]} {name!r} (shipped: "
                            f"{', '.join(have) if have else 'none found'}); looked in "
                            f"{', '.join(str(d) for d in dirs)}")


def resolve(path: str | os.PathLike, kind: str) -> Path:
    """``path`` when it names a file (or anything but a bare name), else the shipped file of
    that name (module doc): FileNotFoundError when neither exists."""
    p = Path(path)
    text = os.fspath(path)
    if p.is_file() or os.sep in text or "/" in text or not text:
        return p
    try:
        return find(kind, text)
    except FileNotFoundError:
        have = names(kind)
        raise FileNotFoundError(f"{text}: no such file (nor a shipped {_WHAT[kind]}: "
                                f"{', '.join(have) if have else 'none found'})") from None
