"""pytest plugin for SITL tests (registered by the package: entry point ``pytest11``).

Fixtures
    ``qball_stack``: one running :class:`qball_flights.harness.SitlStack` with the default
    options, stopped after the test. Options come from a marker,
    ``@pytest.mark.qball_stack(controller="adp", seed=3)``, and from indirect
    parametrization, ``@pytest.mark.parametrize("qball_stack", [{"seed": 1}], indirect=True)``
    (a parameter overrides the marker, which overrides the defaults).

    ``qball_stack_factory``: ``qball_stack_factory(**options)`` starts a stack (several
    vehicles, custom options); all are stopped after the test.

Logs
    Every stack of a test writes its tlog, truth log and process logs to a folder of its own.
    ``--qball-keep-logs DIR`` puts that folder under ``DIR/<test id>/`` (``stack0``,
    ``stack1``, ... inside; the id of a parametrized test, or one with other characters
    than a path and names hold, gets a short hash of itself appended, so two tests do not
    share a folder), deletes it when the test passed and
    keeps it otherwise (failed, errored, skipped, or interrupted by Ctrl-C).
    Without the option the logs go to pytest's temporary directory. A failed test's report
    gets a section "qball logs" with the paths.

The plugin imports nothing heavy until a fixture is used, so it costs nothing in test runs
that do not fly.
"""
from __future__ import annotations

import hashlib
import re
import shutil
from pathlib import Path

import pytest

_LOGS_KEY = pytest.StashKey[list]()  # the log folders of the item's stacks
_REPORTS_KEY = pytest.StashKey[dict]()  # phase -> report of the item
_TMP_KEY = pytest.StashKey[Path]()  # the item's log folder without --qball-keep-logs


def pytest_addoption(parser) -> None:
    group = parser.getgroup("qball", "qball-sitl SITL tests")
    group.addoption("--qball-keep-logs", metavar="DIR", default=None,
                    help="keep the tlog, truth log and process logs of tests in "
                         "DIR/<test id>/ unless the test passed (failed, errored, skipped or "
                         "interrupted)")


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "qball_stack(**options): options of the qball_stack fixture "
                   "(qball_flights.harness.start_stack keywords)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    item.stash.setdefault(_REPORTS_KEY, {})[rep.when] = rep
    dirs = item.stash.get(_LOGS_KEY, None)
    if rep.failed and dirs:
        lines = []
        for d in dirs:
            lines.append(f"{d}/")
            names = sorted(p.name for p in d.iterdir()) if d.is_dir() else []
            lines += [f"  {name}" for name in names or ["(no log written)"]]
        rep.sections.append(("qball logs", "\n".join(lines)))


def _test_dir(request) -> tuple[Path, bool]:
    """The folder of this test's logs and whether it is the kept one (--qball-keep-logs)."""
    keep = request.config.getoption("--qball-keep-logs")
    if keep:
        d = Path(keep) / _folder_name(request.node.nodeid)
        if d.exists():  # a previous run's logs of this test
            shutil.rmtree(d)
        return d, True
    return request.node.stash.setdefault(
        _TMP_KEY, Path(request.getfixturevalue("tmp_path")) / "qball-logs"), False



#: a test id of a path and names only (``tests/test_x.py::TestA::test_b``)
_PLAIN_ID = re.compile(r"[A-Za-z0-9_.\-/]+(::[A-Za-z0-9_]+)*")


def _folder_name(nodeid: str) -> str:
    """The test's log folder name: its id as a file name, with a hash of the id appended when
    the id is more than a path and names (parameters: ``[a/b]`` and ``[a_b]`` would
    otherwise share one)."""
    from qball_flights.harness import safe_name

    name = safe_name(nodeid)
    if not _PLAIN_ID.fullmatch(nodeid):
        name += "-" + hashlib.sha1(nodeid.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return name


@pytest.fixture
def qball_stack_factory(request):
    """``make(**options)`` -> a started :class:`qball_flights.harness.SitlStack`."""
    from qball_flights.harness import start_stack

    base, kept = _test_dir(request)
    stacks = []
    dirs = request.node.stash.setdefault(_LOGS_KEY, [])

    def make(**options):
        log_dir = base / f"stack{len(stacks)}"
        options.setdefault("log_dir", log_dir)
        dirs.append(Path(options["log_dir"]))
        stack = start_stack(**options)
        stacks.append(stack)
        return stack

    yield make
    for s in stacks:
        s.close()
    if kept and _passed(request.node) and base.exists():
        shutil.rmtree(base, ignore_errors=True)


def _passed(item) -> bool:
    """The test passed: its call ran and passed, and nothing before it failed (an interrupted
    or skipped test has no passed call: its logs are kept)."""
    reports = item.stash.get(_REPORTS_KEY, {})
    call = reports.get("call")
    return call is not None and call.passed and not any(r.failed for r in reports.values())


@pytest.fixture
def qball_stack(request, qball_stack_factory):
    """A running stack; options from ``@pytest.mark.qball_stack(...)`` and indirect
    parametrization (see the module doc)."""
    options = {}
    # markers of the module, the class and the function merge: the closest one wins per option
    for marker in reversed(list(request.node.iter_markers("qball_stack"))):
        if marker.args:
            raise pytest.UsageError("@pytest.mark.qball_stack takes keyword options only, "
                                    "e.g. qball_stack(controller='adp', seed=3)")
        options.update(marker.kwargs)
    param = getattr(request, "param", None)
    if param is not None:
        if not isinstance(param, dict):
            raise pytest.UsageError(f"an indirect parameter of qball_stack is a dict of "
                                    f"options, got {param!r}")
        options.update(param)
    return qball_stack_factory(**options)
