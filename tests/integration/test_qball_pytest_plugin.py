"""The pytest plugin (qball_flights.pytest_plugin, registered by the package's ``pytest11``
entry point), run the way a user runs it: a test file in an empty folder, its own pytest
process, real stacks."""
from __future__ import annotations

import json
import os
import textwrap
import time
from pathlib import Path

pytest_plugins = ["pytester"]

#: pytester gives the inner run a HOME of its own: point it at the real kernel cache (read
#: here, at import, before pytester changes HOME), or it compiles every numba kernel again
_CACHE_HOME = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")

USER_TESTS = textwrap.dedent('''
    import json
    import os

    import pytest

    from gcs_tools import mavclient as mc

    def _record(stack):
        with open(os.environ["QBALL_PIDS_FILE"], "a") as f:
            f.write(json.dumps(list(stack.pids.values())) + "\\n")

    @pytest.mark.qball_stack(controller="adp", seed=3)
    @pytest.mark.parametrize("qball_stack", [{"seed": 5}], indirect=True)
    def test_options_and_client_addresses(qball_stack):
        _record(qball_stack)
        assert qball_stack.options.controller == "adp"  # from the marker
        assert qball_stack.options.seed == 5  # the parameter overrides the marker
        assert qball_stack.sysid == 1
        for address in (qball_stack.mavproxy_master,
                        qball_stack.mavsdk_address.replace("://", ":")):
            with mc.Connection(mc.parse_endpoint(address)) as other:
                assert other.connect(30.0).sysid == qball_stack.sysid
        qball_stack.gcs.arm()
        qball_stack.wait_armed(timeout_s=2.0)

    def test_two_vehicles_then_a_wait_that_fails(qball_stack_factory):
        a = qball_stack_factory()
        b = qball_stack_factory(controller="bks")
        _record(a)
        _record(b)
        assert {a.sysid, b.sysid} == {1, 2}
        assert not set(a.ports.__dict__.values()) & set(b.ports.__dict__.values()) - {None}
        a.wait_mode("MISSION", timeout_s=1.0)  # never selected: NotAchieved
''')


def _all_gone(pids, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(os.path.exists(f"/proc/{p}") for p in pids):
            return True
        time.sleep(0.05)
    return False


def test_fixtures_keep_the_logs_of_failed_tests_only(pytester, tmp_path, monkeypatch):
    pids_file = tmp_path / "pids.jsonl"
    monkeypatch.setenv("QBALL_PIDS_FILE", str(pids_file))
    monkeypatch.setenv("XDG_CACHE_HOME", _CACHE_HOME)
    pytester.makepyfile(test_user=USER_TESTS)
    keep = tmp_path / "kept"
    result = pytester.runpytest_subprocess("--qball-keep-logs", str(keep), "-p",
                                           "no:cacheprovider", timeout=900)
    out = result.stdout.str()
    result.assert_outcomes(passed=1, failed=1)
    # the failure says what was expected and what was seen
    assert "not achieved: mode AUTO.MISSION (not within 1 s of sim time" in out
    assert "last seen at t = " in out and "mode POSCTL, disarmed" in out
    assert "recent STATUSTEXT" in out
    # the failed test's logs are kept, under its id, and named in its report
    failed_dir = keep / "test_user.py_test_two_vehicles_then_a_wait_that_fails"
    for k in (0, 1):
        names = {p.name for p in (failed_dir / f"stack{k}").iterdir()}
        assert {"flight.tlog", "truth.bin", "sitl.log", "autopilot.log"} <= names
        assert (failed_dir / f"stack{k}" / "truth.bin").stat().st_size > 16
    assert "qball logs" in out and f"{failed_dir}/stack1/" in out
    # the passing test's are not
    assert sorted(p.name for p in keep.iterdir()) == [failed_dir.name]
    # and no process of any of the three stacks is left
    pids = [p for line in pids_file.read_text().splitlines() for p in json.loads(line)]
    assert len(pids) == 6
    assert _all_gone(pids)


FAILING_WAIT = textwrap.dedent('''
    def test_a_wait_that_fails(qball_stack):
        qball_stack.wait_altitude(5.0, timeout_s=0.5)  # on the ground: NotAchieved
''')


def test_a_failed_wait_shows_the_users_line_and_the_message_not_the_harness(pytester,
                                                                             monkeypatch):
    """With pytest's default traceback, a NotAchieved points at the user's line: the frames
    of qball_flights (the wait method, wait_for) are hidden (``__tracebackhide__``)."""
    monkeypatch.setenv("XDG_CACHE_HOME", _CACHE_HOME)
    pytester.makepyfile(test_user_wait=FAILING_WAIT)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", timeout=600)
    out = result.stdout.str()
    result.assert_outcomes(failed=1)
    assert ">       qball_stack.wait_altitude(5.0, timeout_s=0.5)" in out
    assert "NotAchieved: not achieved: altitude 5 m within 0.1 m (not within 0.5 s" in out
    # the traceback ends at the user's line, and shows no frame of the harness's code
    end = "test_user_wait.py:2: NotAchieved"
    assert end in out, out
    traceback = out[out.index("def test_a_wait_that_fails"):out.index(end)]
    for frame_of_ours in ("qball_flights/", "waits.py", "harness.py", "wait_for("):
        assert frame_of_ours not in traceback, traceback


OWN_CONTROLLER_TEST = textwrap.dedent('''
    import pytest

    @pytest.mark.qball_stack(controller="my_pd_ctrl:PD")
    def test_my_controller_starts(qball_stack):
        qball_stack.wait_sim_time(1.0)
''')


def test_a_controller_beside_the_users_test_reaches_the_autopilot_from_another_folder(
        pytester, monkeypatch):
    """Given a controller module beside the user's test (``proj/my_pd_ctrl.py``, named
    ``my_pd_ctrl:PD``) and pytest run from the folder above (``pytest proj/test_own.py``),
    When the stack starts, Then qball-autopilot imports the module the test process imported
    (pytest put ``proj/`` on the test's ``sys.path`` only: the autopilot exited with
    "cannot import 'my_pd_ctrl'", found by review)."""
    monkeypatch.setenv("XDG_CACHE_HOME", _CACHE_HOME)
    proj = pytester.mkdir("proj")
    example = Path(__file__).resolve().parents[2] / "examples" / "controllers" / "pd_hover.py"
    (proj / "my_pd_ctrl.py").write_text(example.read_text())
    (proj / "test_own.py").write_text(OWN_CONTROLLER_TEST)
    result = pytester.runpytest_subprocess("proj/test_own.py", "-p", "no:cacheprovider",
                                           timeout=600)
    result.assert_outcomes(passed=1)


KINDS_OF_OUTCOME = textwrap.dedent('''
    import pytest

    pytestmark = pytest.mark.qball_stack(controller="adp", seed=1)

    @pytest.mark.qball_stack(seed=3)
    def test_markers_merge(qball_stack):
        assert (qball_stack.options.controller, qball_stack.options.seed) == ("adp", 3)

    @pytest.mark.parametrize("case", ["6.7/240", "6.7_240"])
    def test_ids_that_read_alike(qball_stack, case):
        assert False, case

    def test_skipped_in_flight(qball_stack):
        pytest.skip("not today")
''')

INTERRUPTED = textwrap.dedent('''
    def test_interrupted(qball_stack):
        qball_stack.wait_sim_time(0.5)
        raise KeyboardInterrupt  # as Ctrl-C on a hung flight
''')


def test_kept_logs_are_deleted_only_for_a_pass_one_folder_per_test_and_markers_merge(
        pytester, tmp_path, monkeypatch):
    """Given --qball-keep-logs, Then a passed test's logs are deleted and every other's kept
    (failed, skipped, interrupted: an interrupted test's logs were deleted), two test ids that
    read alike as file names (``[6.7/240]``, ``[6.7_240]``) keep two folders (they shared one,
    the second run's replacing the first's), and a module's qball_stack marker merges with the
    test's (the test's was the only one read)."""
    monkeypatch.setenv("XDG_CACHE_HOME", _CACHE_HOME)
    pytester.makepyfile(test_kinds=KINDS_OF_OUTCOME)
    keep = tmp_path / "kept"
    result = pytester.runpytest_subprocess("test_kinds.py", "--qball-keep-logs", str(keep),
                                           "-p", "no:cacheprovider", timeout=900)
    result.assert_outcomes(passed=1, failed=2, skipped=1)
    kept = sorted(p.name for p in keep.iterdir())
    alike = [n for n in kept if n.startswith("test_kinds.py_test_ids_that_read_alike")]
    assert len(alike) == 2 and len(set(alike)) == 2, kept
    assert any(n.startswith("test_kinds.py_test_skipped_in_flight") for n in kept), kept
    assert not any("markers_merge" in n for n in kept), kept
    for name in alike:
        assert (keep / name / "stack0" / "flight.tlog").is_file()
        assert name in result.stdout.str()  # each report names its own folder
    pytester.makepyfile(test_interrupted=INTERRUPTED)
    result = pytester.runpytest_subprocess("test_interrupted.py", "--qball-keep-logs",
                                           str(keep), "-p", "no:cacheprovider", timeout=900)
    assert result.ret == 2  # pytest's "interrupted"
    # (its id, relative to the root pytest chose for this run, may start with a folder)
    folder = [p for p in keep.iterdir() if p.name.endswith("test_interrupted.py_test_interrupted")]
    assert len(folder) == 1 and (folder[0] / "stack0" / "flight.tlog").is_file(), \
        sorted(p.name for p in keep.iterdir())
