"""README "Layout" is a pinned claim: every module of the project's packages is listed there
(under its package, a nested one with its folder), and every module it lists exists."""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
PACKAGES = ("qball_common", "sitl", "autopilot", "gcs_tools", "qball_flights",
            "qball_experiments", "qball_faults")
_PY = re.compile(r"\b([A-Za-z_][A-Za-z0-9_]*\.py)\b")


def _layout_blocks() -> dict[str, str]:
    """The text of each package's block in the Layout section's module listing."""
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    listing = max(section.split("```")[1::2], key=len)  # the module listing (the long block)
    blocks: dict[str, list[str]] = {}
    current = None
    for line in listing.splitlines():
        head = line.split()[0] if line.strip() else ""
        if not line.startswith(" ") and head.endswith("/"):
            current = head.rstrip("/")
            blocks.setdefault(current, [])
            line = line[len(head):]
        if current is not None:
            blocks[current].append(line)
    return {name: "\n".join(lines) for name, lines in blocks.items()}


def _modules(package: str) -> list[Path]:
    return sorted(p.relative_to(REPO / package) for p in (REPO / package).rglob("*.py")
                  if p.name not in ("__init__.py", "__main__.py"))


def test_every_module_of_the_packages_is_listed_under_its_package():
    blocks = _layout_blocks()
    missing = []
    for package in PACKAGES:
        block = blocks.get(package, "")
        for rel in _modules(package):
            named = set(_PY.findall(block))
            folders_listed = all(f"{part}/" in block for part in rel.parts[:-1])
            if rel.name not in named or not folders_listed:
                missing.append(f"{package}/{rel}")
    assert not missing, f"README Layout does not list: {missing}"


def test_every_module_the_layout_lists_exists():
    blocks = _layout_blocks()
    stale = []
    for package in PACKAGES:
        names = {rel.name for rel in _modules(package)}
        stale += [f"{package}: {n}" for n in _PY.findall(blocks.get(package, ""))
                  if n not in names]
    assert not stale, f"README Layout lists modules that do not exist: {stale}"
