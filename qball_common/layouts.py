"""Layout tables of the flat arrays the compiled kernels work on.

Every flat kernel array (the simulator's state, parameters, noise rows and sensor frame, the
estimator's and the control laws' arrays, the HIL codec tables) is described by one
:class:`Layout`: its fields in order, each with a size, a unit, a frame and a description. The
table generates the offsets (``X_POS``, ``X_VEL``, ...: prefix + field name), the total size
(``N_STATE``) and a summary for the module docstring; :meth:`Layout.export` writes them into
the owning module as plain module-level ``int`` names, which numba reads as compile-time
constants (an index ``X[X_QUAT + 1]`` compiles to the same code as ``X[7]``).

A table is checked when it is built (:func:`check`): fields do not overlap, and every index
below the size belongs to a field unless the table declares the gap (a :func:`reserved`
field). Offsets are implicit (each field starts where the previous one ended) unless a field
gives ``at`` explicitly. Every layout built registers itself in :data:`REGISTRY`, so a test can
check all of them, and that no two use the same prefix.

This module is a leaf (no imports of the project); it is part of the kernel cache key
(:mod:`qball_common.jit_cache`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Field", "Layout", "LayoutError", "reserved", "check", "REGISTRY"]


class LayoutError(ValueError):
    """A layout table is inconsistent (overlap, undeclared gap, bad size, duplicate name)."""


@dataclass(frozen=True)
class Field:
    """One named run of entries of a flat array."""
    name: str  # offset name without the prefix, e.g. "POS" -> X_POS
    size: int = 1  # number of entries
    unit: str = ""  # SI unit of the entries ("" for flags, counts and dimensionless values)
    frame: str = ""  # coordinate frame of a vector (world ENU, body FLU, ...), "" for scalars
    description: str = ""
    at: int | None = None  # explicit offset (None: right after the previous field)
    gap: bool = False  # a declared gap (reserved entries): no offset name is generated


def reserved(size: int, description: str = "reserved", at: int | None = None) -> Field:
    """A declared gap of ``size`` entries (no offset name is generated for it)."""
    return Field("_reserved", size, description=description, at=at, gap=True)


@dataclass(frozen=True)
class Layout:
    """One flat array's table: ``prefix`` + field name is each field's offset name, and
    ``size_name`` names the total size."""
    array: str  # the array's name in the kernels, e.g. "X"
    prefix: str  # offset name prefix, e.g. "X_"
    size_name: str  # name of the total size, e.g. "N_STATE"
    title: str
    fields: tuple[Field, ...]
    register: bool = field(default=True, repr=False, compare=False)  # add to REGISTRY
    offsets: dict = field(init=False, repr=False, compare=False)
    size: int = field(init=False, compare=False)

    def __post_init__(self):
        offsets: dict[str, int] = {}
        spans = []
        pos = 0
        for f in self.fields:
            start = pos if f.at is None else f.at
            if f.size < 1:
                raise LayoutError(f"{self.array}: field {f.name} has size {f.size}")
            if not f.gap:
                name = self.prefix + f.name
                if name in offsets:
                    raise LayoutError(f"{self.array}: {name} defined twice")
                offsets[name] = start
            spans.append((start, start + f.size, f))
            pos = start + f.size
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "size", max((b for _, b, _ in spans), default=0))
        check(self, spans)
        if self.register:
            REGISTRY.append(self)

    def spans(self) -> list[tuple[int, int, Field]]:
        """(start, end, field) of every field, in table order (gaps included)."""
        out = []
        pos = 0
        for f in self.fields:
            start = pos if f.at is None else f.at
            out.append((start, start + f.size, f))
            pos = start + f.size
        return out

    def constants(self) -> dict[str, int]:
        """The generated names: every field's offset and the total size."""
        return {**self.offsets, self.size_name: self.size}

    def export(self, namespace: dict) -> None:
        """Write :meth:`constants` into a module's namespace (``globals()``) as plain ints."""
        for name, value in self.constants().items():
            if name in namespace and namespace[name] != value:
                raise LayoutError(f"{name} is already {namespace[name]}, the table says {value}")
            namespace[name] = int(value)

    def get_field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name and not f.gap:
                return f
        raise KeyError(f"{self.array} has no field {name!r}")

    def slice(self, name: str) -> slice:
        """The index range of one field."""
        start = self.offsets[self.prefix + name]
        return slice(start, start + self.get_field(name).size)

    def summary(self) -> str:
        """A docstring block: one line per field (range, name, unit, frame, description)."""
        lines = [f"{self.title} ``{self.array}`` ({self.size_name} = {self.size} entries)::", ""]
        for start, end, f in self.spans():
            rng = f"{self.array}[{start}]" if end - start == 1 else f"{self.array}[{start}:{end}]"
            name = "(reserved)" if f.gap else self.prefix + f.name
            what = ", ".join(s for s in (f.description, f.frame, f.unit) if s)
            lines.append(f"    {rng:<14} {name:<18} {what}")
        return "\n".join(lines) + "\n"


def check(layout: Layout, spans=None) -> None:
    """Raise :class:`LayoutError` if two fields of ``layout`` overlap or an index below its
    size belongs to no field (and no declared gap)."""
    spans = layout.spans() if spans is None else spans
    owner: dict[int, str] = {}
    for start, end, f in spans:
        if start < 0:
            raise LayoutError(f"{layout.array}: field {f.name} starts at {start}")
        for i in range(start, end):
            if i in owner:
                raise LayoutError(f"{layout.array}: index {i} is in both {owner[i]} and {f.name}")
            owner[i] = f.name
    size = max((end for _, end, _ in spans), default=0)
    missing = [i for i in range(size) if i not in owner]
    if missing:
        raise LayoutError(f"{layout.array}: indices {missing} belong to no field "
                          f"(declare a gap with reserved())")


#: every layout built so far, in the order the modules were imported
REGISTRY: list[Layout] = []
