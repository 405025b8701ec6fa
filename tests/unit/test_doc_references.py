"""Every reference to a Markdown document resolves: the file exists in the repository and the
cited section number or heading exists in it.

Code and docs cite the project's documents in a few forms, all recognised here:

* a file: ``docs/MODEL.md``, ``MODEL.md``, ``README.md`` (document names are upper case; lower-case
  names such as ``table.md`` are files the programs write, not documents of the repository);
* a bare document name: ``README``, ``MODEL``, ``ARCHITECTURE``, ``CONVENTIONS``;
* either, followed by a section number: ``MODEL.md 2.1``, ``MODEL.md §2.1``,
  ``MODEL.md section 2.1``, ``MODEL 2.5``, ranges ``MODEL.md 2.4-2.5`` (both ends must exist);
* and/or by a quoted heading: ``README "Conventions"``, ``ARCHITECTURE "Frames and units"``,
  ``MODEL.md section 1, "What Table 1 implies"`` (then the heading must lie in that section).
  A heading matches when its text, without its section number, equals the quoted text, or
  when the part before its first colon does (``README "Reliability"`` for "Reliability: lossy
  links, hostile input, crashes"); case and Markdown emphasis are ignored;
* inside a Markdown file, ``§2.1`` with no document before it is a section of that file.

A bare file name resolves against the repository root, then ``docs/``, then the citing file's
folder. Scanned: every ``.py``, ``.md`` and ``.toml`` file of the repository except hidden
folders (``.git``, ``.venv``, ...), ``__pycache__``, ``*.egg-info``, ``results/`` (program
output) and this file (its synthetic examples below are dangling on purpose).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
THIS_FILE = Path(__file__).resolve()
SCANNED_SUFFIXES = (".py", ".md", ".toml")
SKIPPED_DIRS = ("__pycache__", "results")
BARE_NAMES = ("README", "MODEL", "ARCHITECTURE", "CONVENTIONS")
MIN_REAL_REFERENCES = 30  # the repository cites its documents far more often than this

_NUM = r"\d+(?:\.\d+)*"
#: a document that exists nowhere, for the scanner's own tests (built here, so that no search
#: of the tree for document names takes it for a reference)
_GONE = "GONE" + ".md"

_REF_RE = re.compile(
    r"(?<![\w/.\-])"
    r"(?:(?P<path>(?:[\w.\-]+/)*[A-Z][A-Z0-9_]*\.md)(?![\w\-])"
    r"|(?P<bare>" + "|".join(BARE_NAMES) + r")(?![\w\-]|\.\w))"
    r"`?"
    r"(?:(?:\s+(?:§\s*|sections?\s+)?|\s*§\s*)(?P<sec>" + _NUM + r")(?!\w|\.\d)"
    r"(?:\s*[-–]\s*(?P<sec2>" + _NUM + r")(?!\w|\.\d))?)?"
    r"(?:\s*[,:]?\s*\"(?P<head>[^\"\n]{1,100})\")?"
)
_LOCAL_SECTION_RE = re.compile(r"§\s*(?P<sec>" + _NUM + r")(?!\w|\.\d)"
                               r"(?:\s*[-–]\s*(?P<sec2>" + _NUM + r")(?!\w|\.\d))?")
_HEADING_RE = re.compile(r"^(?P<hashes>#{1,6})\s+(?P<text>.+?)\s*#*\s*$")
_HEADING_NUM_RE = re.compile(r"^(?:§\s*)?(?P<num>" + _NUM + r")\.?(?:\s+|$)")
_FENCE_RE = re.compile(r"^\s*(```|~~~)")


@dataclass(frozen=True)
class Heading:
    level: int
    number: str | None  # "2.1" for "### 2.1 Translation ...", None when unnumbered
    text: str  # normalised, without the number
    line: int


@dataclass(frozen=True)
class Reference:
    source: Path
    line: int
    text: str  # the reference as written
    doc: str  # the document as written (path or bare name)
    sections: tuple[str, ...]
    heading: str | None


def _normalise(text: str) -> str:
    text = re.sub(r"[`*_]", "", text)
    return " ".join(text.split()).casefold()


def parse_headings(markdown: str) -> list[Heading]:
    """ATX headings outside fenced code blocks, with their section numbers split off."""
    out = []
    in_fence = False
    for i, raw in enumerate(markdown.splitlines(), start=1):
        if _FENCE_RE.match(raw):
            in_fence = not in_fence
            continue
        if in_fence:
            continue
        m = _HEADING_RE.match(raw)
        if not m:
            continue
        text = m.group("text").strip()
        num = _HEADING_NUM_RE.match(text)
        number = num.group("num") if num else None
        if num:
            text = text[num.end():]
        out.append(Heading(len(m.group("hashes")), number, _normalise(text), i))
    return out


def find_references(text: str, source: Path) -> list[Reference]:
    """Every document reference in ``text`` (the contents of ``source``)."""
    refs = []
    spans = []
    for m in _REF_RE.finditer(text):
        doc = m.group("path") or m.group("bare")
        sections = tuple(s for s in (m.group("sec"), m.group("sec2")) if s)
        line = text.count("\n", 0, m.start()) + 1
        refs.append(Reference(source, line, " ".join(m.group(0).split()), doc, sections,
                              m.group("head")))
        spans.append((m.start(), m.end()))
    if source.suffix == ".md":
        for m in _LOCAL_SECTION_RE.finditer(text):
            if any(a <= m.start() < b for a, b in spans):
                continue
            sections = tuple(s for s in (m.group("sec"), m.group("sec2")) if s)
            line = text.count("\n", 0, m.start()) + 1
            refs.append(Reference(source, line, m.group(0), source.name, sections, None))
    return refs


def resolve_document(doc: str, source: Path, root: Path) -> Path | None:
    """The file a document reference names, or None when there is none."""
    if source.suffix == ".md" and doc == source.name and "/" not in doc:
        return source  # a local section reference
    name = doc if doc.endswith(".md") else doc + ".md"
    candidates = [root / name]
    if "/" not in name:
        candidates.append(root / "docs" / name)
    candidates.append(source.parent / name)
    for c in candidates:
        if c.is_file():
            return c
    return None


def _section_span(headings: list[Heading], number: str) -> tuple[int, int] | None:
    """Indices [start, end) of the headings inside the numbered section (itself included)."""
    for i, h in enumerate(headings):
        if h.number == number:
            end = i + 1
            while end < len(headings) and headings[end].level > h.level:
                end += 1
            return i, end
    return None


def _heading_matches(h: Heading, wanted: str) -> bool:
    return h.text == wanted or h.text.split(":", 1)[0].strip() == wanted


def check_reference(ref: Reference, root: Path) -> str | None:
    """None when the reference resolves, else a one-line reason."""
    target = resolve_document(ref.doc, ref.source, root)
    if target is None:
        return f"no document {ref.doc!r} in the repository"
    if not ref.sections and ref.heading is None:
        return None
    headings = parse_headings(target.read_text(encoding="utf-8"))
    where = target.relative_to(root) if target.is_relative_to(root) else target
    spans = []
    for number in ref.sections:
        span = _section_span(headings, number)
        if span is None:
            return f"{where} has no section {number}"
        spans.append(span)
    if ref.heading is not None:
        wanted = _normalise(ref.heading)
        lo, hi = spans[0] if spans else (0, len(headings))
        if not any(_heading_matches(h, wanted) for h in headings[lo:hi]):
            inside = f" in section {ref.sections[0]}" if spans else ""
            return f"{where} has no heading {ref.heading!r}{inside}"
    return None


def _skipped_dir(name: str) -> bool:
    return name.startswith(".") or name in SKIPPED_DIRS or name.endswith(".egg-info")


def scanned_files(root: Path) -> list[Path]:
    """The .py, .md and .toml files under ``root``, skipped folders pruned (never entered)."""
    out = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not _skipped_dir(d))
        for name in sorted(files):
            path = Path(folder) / name
            if path.suffix in SCANNED_SUFFIXES and path.resolve() != THIS_FILE:
                out.append(path)
    return out


def dangling_references(root: Path) -> tuple[list[Reference], list[str]]:
    """All references found under ``root`` and the problems ("file:line: ref: reason")."""
    refs = []
    problems = []
    for path in scanned_files(root):
        for ref in find_references(path.read_text(encoding="utf-8"), path):
            refs.append(ref)
            reason = check_reference(ref, root)
            if reason:
                problems.append(f"{path.relative_to(root)}:{ref.line}: {ref.text!r}: {reason}")
    return refs, problems


# --- the repository ------------------------------------------------------------------------


def test_every_document_reference_in_the_repository_resolves():
    """Given every .py, .md and .toml file of the repository,
    when each reference to a Markdown document is resolved,
    then every cited file exists and every cited section number and heading exists in it
    (and the scan did find the repository's citations: at least MIN_REAL_REFERENCES, among
    them the tension closed form cited by the simulator core)."""
    refs, problems = dangling_references(REPO_ROOT)
    assert not problems, "dangling document references:\n" + "\n".join(problems)
    assert len(refs) >= MIN_REAL_REFERENCES
    assert any(r.source == REPO_ROOT / "sitl" / "dynamics.py" and r.sections == ("2.1",)
               for r in refs)


def test_the_documents_the_code_cites_exist_with_their_sections():
    """Given the documents the code relies on,
    then docs/MODEL.md has the numbered sections the code cites (1, 2, 2.1, 2.4, 2.5, 3) and
    docs/ARCHITECTURE.md the "Frames and units" section the frame modules cite."""
    model = {h.number for h in parse_headings((REPO_ROOT / "docs" / "MODEL.md").read_text())}
    assert {"1", "1.5", "2", "2.1", "2.4", "2.5", "3"} <= model
    arch = {h.text for h in parse_headings((REPO_ROOT / "docs" / "ARCHITECTURE.md").read_text())}
    assert "frames and units" in arch


# --- the scanner, on synthetic repositories ------------------------------------------------


MODEL_DOC = """# Model

Intro, see §2.1 and §1.1-2.4.

## 1. Checks

### 1.1 What Table 1 implies

## 2. Model

### 2.1 Rope

### 2.4 Drag

```
## 7. not a heading (code block)
```
"""

README_DOC = """# Project

## Conventions

## Reliability: lossy links, hostile input, crashes
"""


def _repo(tmp_path: Path, text: str, name: str = "mod.py") -> Path:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "MODEL.md").write_text(MODEL_DOC, encoding="utf-8")
    (tmp_path / "README.md").write_text(README_DOC, encoding="utf-8")
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / name).write_text(text, encoding="utf-8")
    return tmp_path


def _problems(tmp_path: Path, text: str, name: str = "mod.py") -> list[str]:
    return dangling_references(_repo(tmp_path, text, name))[1]


@pytest.mark.parametrize("text", [
    '"""Tension: MODEL.md 2.1."""',
    '"""Tension: docs/MODEL.md §2.1."""',
    '"""Tension: MODEL.md § 2.1."""',
    '"""Tension: MODEL.md section 2.1, drag in MODEL.md sections 2.1-2.4."""',
    '"""Drag: MODEL 2.4 (bare name)."""',
    '"""Checks: MODEL.md section 1, "What Table 1 implies"."""',
    '"""Frames: README "Conventions"; faults: README "Reliability"."""',
    '"""Frames: README\n"Conventions" (across a line break)."""',
    '"""See the README, `docs/MODEL.md` and MODEL.md convention."""',
    '"""Writes table.md and results/summary.md (program output, not documents)."""',
    '"""https://example.org/x/' + 'NOPE' + '.md is a web address."""',
    "# MOT_W_MODEL and _MODEL_PREFIXES are names, not documents\n",
])
def test_scanner_accepts_references_that_resolve(tmp_path, text):
    """Given a synthetic repository with docs/MODEL.md (sections 1, 1.1, 2, 2.1, 2.4) and a README
    (headings "Conventions", "Reliability: ..."),
    when a source file holds only references that resolve (or none),
    then the scanner reports nothing."""
    assert _problems(tmp_path, text) == []


@pytest.mark.parametrize("text, reason", [
    ('"""See docs/' + _GONE + '."""', f"no document 'docs/{_GONE}'"),
    ('"""See ' + _GONE + '."""', f"no document '{_GONE}'"),
    ('"""Frames: ARCHITECTURE "Frames and units"."""', "no document 'ARCHITECTURE'"),
    ('"""Turbulence: MODEL.md 2.5."""', "has no section 2.5"),
    ('"""Turbulence: MODEL 2.5."""', "has no section 2.5"),
    ('"""Turbulence: MODEL.md §2.5."""', "has no section 2.5"),
    ('"""Wind: MODEL.md section 3."""', "has no section 3"),
    ('"""Wind and turbulence: MODEL.md 2.4-2.5."""', "has no section 2.5"),
    ('"""Code block: MODEL.md 7."""', "has no section 7"),
    ('"""Swing: README "payload swing"."""', "has no heading 'payload swing'"),
    ('"""Table: MODEL.md section 2, "What Table 1 implies"."""',
     "has no heading 'What Table 1 implies' in section 2"),
])
def test_scanner_reports_a_dangling_reference(tmp_path, text, reason):
    """Given the same synthetic repository,
    when a source file cites a missing document, section or heading,
    then the scanner reports exactly that reference, with its file, line and reason."""
    problems = _problems(tmp_path, text)
    assert len(problems) == 1, problems
    assert problems[0].startswith("pkg/mod.py:1: ") and reason in problems[0], problems


def test_scanner_checks_local_section_references_of_markdown_files(tmp_path):
    """Given docs/MODEL.md citing its own §2.1 and §1.1-2.4 (they exist) and a docs/MODEL_NOTES.md
    with a section 1 citing its own §1, §9 and §1-9 on lines 3 and 4,
    then only §9 and the end of the range are reported, at their lines; the §2.1 after the
    document name MODEL.md is a section of MODEL.md, not of MODEL_NOTES.md."""
    root = _repo(tmp_path, "")
    (root / "docs" / "MODEL_NOTES.md").write_text(
        "# Notes\n\n## 1. One, see §1\n§9, §1-9 and MODEL.md §2.1\n", encoding="utf-8")
    assert dangling_references(root)[1] == [
        "docs/MODEL_NOTES.md:4: '§9': docs/MODEL_NOTES.md has no section 9",
        "docs/MODEL_NOTES.md:4: '§1-9': docs/MODEL_NOTES.md has no section 9",
    ]


def test_scanner_reports_the_line_of_each_reference(tmp_path):
    """Given a file with a good reference on line 1 and two dangling ones on lines 3 and 4,
    then the two are reported with their line numbers, in order."""
    problems = _problems(tmp_path, '# MODEL.md 2.1\n\n# MODEL.md 8\n# docs/X.md\n')
    assert [p.split(": ")[0] for p in problems] == ["pkg/mod.py:3", "pkg/mod.py:4"]


def test_scanner_scans_py_md_and_toml_but_not_hidden_or_output_folders(tmp_path):
    """Given dangling references in a .toml file, a .md file, a hidden folder and results/,
    then the .toml and .md ones are reported and the other two are not scanned."""
    root = _repo(tmp_path, "# MODEL.md 8\n", name="cfg.toml")
    (root / "docs" / "MODEL_NOTES.md").write_text("See MODEL.md 8.\n", encoding="utf-8")
    for hidden in (".venv", "results"):
        (root / hidden).mkdir()
        (root / hidden / "x.py").write_text(f"# docs/{_GONE}\n", encoding="utf-8")
    problems = dangling_references(root)[1]
    assert sorted(p.split(":")[0] for p in problems) == ["docs/MODEL_NOTES.md", "pkg/cfg.toml"]
