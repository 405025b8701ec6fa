"""No console script prints a traceback for a bad argument or input file.

Every script of ``pyproject.toml`` ``[project.scripts]`` (but qball-campaign, covered by its
own tests) and every ``qball-gcs`` subcommand runs, as a subprocess through its entry point,
against a table of bad arguments and bad files. Each must exit with code 2 and print exactly
one line on stderr that names the argument (or the file), and no "Traceback" anywhere.

Fast by construction: every bad value here is refused while parsing or while reading the
inputs, before a socket, a simulator or a flight starts (a case that did start something would
run into the per-case timeout and fail). Nothing listens on the ports these commands would use:
a command that got past its checks would time out and exit 1, which fails the case too.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CASE_TIMEOUT_S = 60.0  # wall, generous for a loaded machine; a parse error takes < 1 s
NOT_HERE: set[str] = set()  # every script has its cases here


def _scripts() -> dict[str, str]:
    with open(REPO / "pyproject.toml", "rb") as f:
        return dict(tomllib.load(f)["project"]["scripts"])


SCRIPTS = _scripts()


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """Bad input files, by name."""
    d = tmp_path_factory.mktemp("bad_inputs")
    out = {}

    def put(name: str, data: bytes | str) -> None:
        p = d / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        out[name] = str(p)

    home = "0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1\n"
    put("far_lat.waypoints", "QGC WPL 110\n" + home
        + "1\t0\t3\t16\t0\t0.1\t0\t0\t1e30\t8.5456\t1.5\t1\n")
    rows = "".join(f"{k}\t0\t3\t16\t0\t0.1\t0\t0\t47.3978\t8.5456\t1.5\t1\n"
                   for k in range(1, 65537))
    put("huge.waypoints", "QGC WPL 110\n" + home + rows)
    put("binary.plan", bytes(range(256)) * 4)
    put("not_json.plan", "{ this is not json")
    put("garbage.tlog", b"\x00\x01garbage" * 100)
    put("bad.toml", "[sim]\nphysics_rate_hz = 'x'\n")
    put("odd_rate.toml", "[sim]\nphysics_rate_hz = 333.0\n")
    put("slow_rate.toml", "[sim]\nphysics_rate_hz = 100.0\n")
    put("broken.toml", "[sim\n")
    put("not_a_table.toml", "payload = 3\n")
    put("bad.key", "two lines\nare no passphrase\n")
    put("bad.params", "NO_SUCH_PARAM 1\n")
    put("word.params", "MPC_XY_VEL_MAX fast\n")
    put("a_file", "x")
    out["missing"] = str(d / "missing.plan")
    out["in_missing_dir"] = str(d / "no_such_dir" / "back.plan")
    out["dir"] = str(d)
    return out


# (script, args, what the one error line must contain); {name} is a file of ``files``
LINK = ("--timeout", "0.5")
CASES: list[tuple[str, tuple[str, ...], str]] = [
    # --- qball-autopilot
    ("qball-autopilot", ("--gcs-port", "70000"), "--gcs-port"),
    ("qball-autopilot", ("--instance", "70000"), "--instance"),
    ("qball-autopilot", ("--instance", "-1"), "--instance"),
    ("qball-autopilot", ("--hil-rate", "0"), "--hil-rate"),
    ("qball-autopilot", ("--hil-rate", "-5"), "--hil-rate"),
    ("qball-autopilot", ("--hil-rate", "nan"), "--hil-rate"),
    ("qball-autopilot", ("--log-level", "FOO"), "--log-level"),
    ("qball-autopilot", ("--speed", "0"), "--speed"),
    ("qball-autopilot", ("--sitl", "nowhere"), "--sitl"),
    ("qball-autopilot", ("--out", "127.0.0.1:99999"), "--out"),
    ("qball-autopilot", ("--bind", "192.0.2.1"), "--bind"),
    ("qball-autopilot", ("--hil-timeout", "inf"), "--hil-timeout"),
    ("qball-autopilot", ("--spin-us", "-1"), "--spin-us"),
    ("qball-autopilot", ("--spin-us", "nan"), "--spin-us"),
    ("qball-autopilot", ("--controller", "pid"), "--controller"),
    ("qball-autopilot", ("--controller", "json:"), "--controller"),
    ("qball-autopilot", ("--controller", "no_such_module_q:Ctl"), "no_such_module_q"),
    ("qball-autopilot", ("--controller", "json:NoSuchName"), "NoSuchName"),
    ("qball-autopilot", ("--controller", "json:JSONDecoder"), "controller interface"),
    ("qball-autopilot", ("--controller", "no/such/file.py:Ctl"), "no/such/file.py"),
    ("qball-autopilot", ("--params", "{missing}"), "missing.plan"),
    ("qball-autopilot", ("--params", "{bad.params}"), "NO_SUCH_PARAM"),
    ("qball-autopilot", ("--signing-key", "{bad.key}"), "bad.key"),
    # --- qball-sitl
    ("qball-sitl", ("--instance", "70000"), "--instance"),
    ("qball-sitl", ("--hil-port", "-1"), "--hil-port"),
    ("qball-sitl", ("--sim-port", "65536"), "--sim-port"),
    ("qball-sitl", ("--hil-rate", "0"), "--hil-rate"),
    ("qball-sitl", ("--spin-us", "-5"), "--spin-us"),
    ("qball-sitl", ("--spin-us", "inf"), "--spin-us"),
    ("qball-sitl", ("--seed", "-1"), "--seed"),
    ("qball-sitl", ("--log-level", "loud"), "--log-level"),
    ("qball-sitl", ("--speed", "-2"), "--speed"),
    ("qball-sitl", ("--origin", "a,b"), "--origin"),
    ("qball-sitl", ("--origin", "91,0"), "--origin 91,0: GeoOrigin.lat_deg"),
    ("qball-sitl-fleet", ("--origin", "91,0"), "--origin 91,0: GeoOrigin.lat_deg"),
    ("qball-sitl", ("--bind", "192.0.2.1"), "--bind"),
    ("qball-sitl", ("--config", "{missing}"), "missing.plan"),
    ("qball-sitl", ("--config", "{bad.toml}"), "physics_rate_hz"),
    # a physics rate the (default) HIL rate does not fit: both settings named, and rates
    # that do divide it (found by review: "e.g. 250, 200, 500" for 333 Hz)
    ("qball-sitl", ("--config", "{odd_rate.toml}", "--log-level", "WARNING"),
     "hil_rate_hz (--hil-rate) = 250 Hz must divide the physics rate sim.physics_rate_hz = "
     "333 Hz: 333/n for a whole n, e.g. 333, 166.5, 111, 83.25"),
    ("qball-sitl", ("--config", "{slow_rate.toml}", "--log-level", "WARNING"),
     "hil_rate_hz (--hil-rate) = 250 Hz must be in (0, 100]: at most the physics rate "
     "sim.physics_rate_hz = 100 Hz"),
    ("qball-sitl", ("--config", "{broken.toml}"), "broken.toml"),
    ("qball-sitl", ("--config", "{not_a_table.toml}"), "payload must be a table ([payload])"),
    ("qball-sitl", ("--signing-key", "{bad.key}"), "bad.key"),
    ("qball-sitl", ("--hil-port", "0", "--sim-port", "0", "--truth-log",
                    "/nonexistent-qball-dir/t.bin"), "--truth-log /nonexistent-qball-dir/t.bin"),
    # --- qball-sitl-fleet
    ("qball-sitl-fleet", ("--count", "0"), "--count"),
    ("qball-sitl-fleet", ("--count", "3", "--hil-ports", "4560,4561"), "--hil-ports"),
    ("qball-sitl-fleet", ("--count", "2", "--hil-port", "4560"), "--hil-port"),
    ("qball-sitl-fleet", ("--count", "2", "--truth-log", "t.bin"), "--truth-log"),
    ("qball-sitl-fleet", ("--instance", "253", "--count", "2"), "--instance"),
    ("qball-sitl-fleet", ("--config", "{bad.toml}"), "physics_rate_hz"),
    ("qball-sitl-fleet", ("--signing-key", "{bad.key}"), "bad.key"),
    # --- qball-autopilot-fleet
    ("qball-autopilot-fleet", ("--count", "0"), "--count"),
    ("qball-autopilot-fleet", ("--count", "2", "--sitl-ports", "4560"), "--sitl-ports"),
    ("qball-autopilot-fleet", ("--count", "2", "--gcs-ports", "1,2,3"), "--gcs-ports"),
    ("qball-autopilot-fleet", ("--count", "2", "--outs", "127.0.0.1:14550"), "--outs"),
    ("qball-autopilot-fleet", ("--outs", "127.0.0.1:99999"), "--outs"),
    ("qball-autopilot-fleet", ("--count", "2", "--tlog", "f.tlog"), "--tlog"),
    ("qball-autopilot-fleet", ("--instance", "253", "--count", "2"), "--instance"),
    # --- qball-demo
    ("qball-demo", ("--seed", "-1"), "--seed"),
    ("qball-demo", ("--gust-m-s", "20"), "--gust-m-s"),
    ("qball-demo", ("--wind-m-s", "x"), "--wind-m-s"),
    ("qball-demo", ("--out", "{a_file}"), "--out"),
    # --- qball-experiment
    ("qball-experiment", (), "command is required"),
    ("qball-experiment", ("paper", "--seeds", "0"), "--seeds"),
    ("qball-experiment", ("paper", "--jobs", "many"), "--jobs"),
    ("qball-experiment", ("paper", "--controllers", "pid"), "--controllers"),
    ("qball-experiment", ("paper", "--controllers", "rbf,json:JSONDecoder"), "--controllers"),
    ("qball-experiment", ("paper", "--wind", "gale"), "--wind"),
    ("qball-experiment", ("paper", "--out", "{a_file}"), "--out"),
    # --- qball-stack
    ("qball-stack", ("--count", "0"), "--count"),
    ("qball-stack", ("--controller", "pid"), "--controller"),
    ("qball-stack", ("--controller", "no_such_module_here:Ctl"), "cannot import 'no_such_module_here'"),
    ("qball-stack", ("--controller", "no/such/dir/ctl.py:Ctl"), "no controller module file"),
    ("qball-stack", ("--count", "1000"), "--count"),
    ("qball-stack", ("--instance", "70000"), "--instance"),
    ("qball-stack", ("--instance", "250", "--count", "5"), "--instance"),
    ("qball-stack", ("--speed", "0"), "--speed"),
    ("qball-stack", ("--seed", "x"), "--seed"),
    ("qball-stack", ("--out", "x"), "--out"),
    ("qball-stack", ("--duration", "-1"), "--duration"),
    ("qball-stack", ("--spin-us", "-1"), "--spin-us"),
    ("qball-stack", ("--processes", "shared", "--spin-us", "100"), "--spin-us applies"),
    ("qball-stack", ("--log-level", "FOO"), "--log-level"),
    ("qball-stack", ("--processes", "shared", "--groups", "0"), "--groups"),
    ("qball-stack", ("--processes", "shared", "--count", "2", "--groups", "3"), "--groups"),
    ("qball-stack", ("--groups", "2", "--count", "2"), "--groups"),
    ("qball-stack", ("--config", "{bad.toml}"), "physics_rate_hz"),
    ("qball-stack", ("--config", "{missing}"), "missing.plan"),
    ("qball-stack", ("--signing-key", "{bad.key}"), "bad.key"),
    ("qball-stack", ("--tlog-dir", "{a_file}"), "--tlog-dir"),
    ("qball-stack", ("--processes", "threads"), "--processes"),
    # --- qball-campaign
    ("qball-campaign", ("run", "--seeds", "x"), "--seeds"),
    ("qball-campaign", ("run", "--workers", "0"), "--workers"),
    ("qball-campaign", ("run", "--flight-timeout", "-1"), "--flight-timeout"),
    ("qball-campaign", ("run", "--scheduler", "nonsense"), "--scheduler"),
    ("qball-campaign", ("status", "--db", "{missing}"), "no database"),
    # --- qball-router
    ("qball-router", ("--listen", "nowhere"), "--listen"),
    ("qball-router", ("--connect", "tcp/"), "--connect"),
    ("qball-router", ("--duration", "0"), "--duration"),
    ("qball-router", ("--log-level", "x"), "--log-level"),
    # --- qball-netem
    ("qball-netem", ("--target", "x"), "--target"),
    ("qball-netem", ("--target", "127.0.0.1:9", "--loss", "2"), "--loss"),
    ("qball-netem", ("--target", "127.0.0.1:9", "--listen", "127.0.0.1:99999"), "--listen"),
    ("qball-netem", ("--target", "127.0.0.1:9", "--max-queue", "0"), "--max-queue"),
    ("qball-netem", ("--target", "127.0.0.1:9", "--seed", "-1"), "--seed"),
    ("qball-netem", ("--target", "127.0.0.1:9", "--log-level", "x"), "--log-level"),
    # --- qball-paper-flight (the main job)
    ("qball-paper-flight", ("--controller", "no_such_module_here:Ctl"),
     "cannot import 'no_such_module_here'"),
    ("qball-paper-flight", ("--controller", "pid"), "--controller"),
    ("qball-paper-flight", ("--sim-config", "{bad.toml}"), "sim.physics_rate_hz"),
    ("qball-paper-flight", ("--instance", "70000"), "--instance"),
    ("qball-paper-flight", ("--gust-at", "soon"), "--gust-at"),
    # beyond the wind table's limits: refused while parsing, not by the simulator later
    # (they started both processes and exited 1, found by review)
    ("qball-paper-flight", ("--gust-peak", "100"), "[0, 40] m/s"),
    ("qball-paper-flight", ("--gust-at", "1e9"), "[0, 1e+06] s"),
    ("qball-paper-flight", ("--wind-onset", "2e9"), "--wind-onset"),
    ("qball-paper-flight", ("--wind", "gale"), "--wind"),
    # an output directory that cannot be made is bad input, as for the other scripts (it was
    # exit 1; found by review)
    ("qball-paper-flight", ("--free-ports", "--out", "{a_file}/sub"), "cannot make"),
    ("qball-paper-flight", ("--free-ports", "--out", "{a_file}"), "is not a directory"),
    # --- qball-gcs: the command itself
    ("qball-gcs", (), "command is required"),
    ("qball-gcs", ("frobnicate",), "invalid choice"),
    # mission
    ("qball-gcs", ("mission",), "action is required"),
    ("qball-gcs", ("mission", "spiral", "-o", "x.plan", "--turns", "100000"), "turns"),
    ("qball-gcs", ("mission", "spiral", "-o", "x.plan", "--points-per-turn", "0"),
     "--points-per-turn"),
    ("qball-gcs", ("mission", "spiral", "-o", "x.plan", "--radius", "500"), "from home"),
    ("qball-gcs", ("mission", "spiral", "-o", "x.plan", "--origin", "95,0"), "--origin"),
    ("qball-gcs", ("mission", "show", "{binary.plan}"), "binary.plan"),
    ("qball-gcs", ("mission", "show", "{missing}"), "missing.plan"),
    ("qball-gcs", ("mission", "validate", "{not_json.plan}"), "not_json.plan"),
    ("qball-gcs", ("mission", "validate", "{dir}"), "bad_inputs"),
    ("qball-gcs", ("mission", "validate", "x.plan", "--max-items", "0"), "--max-items"),
    ("qball-gcs", ("mission", "upload", "{far_lat.waypoints}", "--force", *LINK), "lat_deg"),
    ("qball-gcs", ("mission", "upload", "{huge.waypoints}", "--force", *LINK), "65535"),
    ("qball-gcs", ("mission", "upload", "{far_lat.waypoints}", *LINK), "--force"),
    ("qball-gcs", ("mission", "upload", "x.plan", "--instance", "70000"), "--instance"),
    ("qball-gcs", ("mission", "download", "--connect", "tcp:1.2.3.4:5"), "--connect"),
    ("qball-gcs", ("mission", "download", "--sysid", "256"), "--sysid"),
    # an output file that cannot be written: refused before anything is downloaded
    ("qball-gcs", ("mission", "download", "-o", "{dir}", *LINK), "is a directory"),
    ("qball-gcs", ("mission", "download", "-o", "{in_missing_dir}", *LINK),
     "no_such_dir: no such directory"),
    ("qball-gcs", ("mission", "download", "-o", "back.kml", *LINK),
     "unknown mission file extension '.kml'"),
    ("qball-gcs", ("mission", "spiral", "-o", "{dir}"), "is a directory"),
    ("qball-gcs", ("mission", "clear", "--timeout", "0"), "--timeout"),
    ("qball-gcs", ("mission", "clear", "--signing-key", "{bad.key}", *LINK), "bad.key"),
    ("qball-gcs", ("mission", "set-current", "-1"), "SEQ"),
    ("qball-gcs", ("mission", "set-current", "70000"), "SEQ"),
    # fly and the operator commands
    ("qball-gcs", ("fly", "{far_lat.waypoints}", "--force", *LINK), "lat_deg"),
    ("qball-gcs", ("fly", "--instance", "70000"), "--instance"),
    ("qball-gcs", ("fly", "--takeoff-alt", "-1"), "--takeoff-alt"),
    ("qball-gcs", ("fly", "--on-interrupt", "panic"), "--on-interrupt"),
    ("qball-gcs", ("arm", "--instance", "70000"), "--instance"),
    ("qball-gcs", ("disarm", "--wait-timeout", "0"), "--wait-timeout"),
    ("qball-gcs", ("takeoff",), "ALT"),
    ("qball-gcs", ("takeoff", "1e30"), "ALT"),
    ("qball-gcs", ("takeoff", "nan"), "ALT"),
    ("qball-gcs", ("land", "--connect", "udpout:127.0.0.1:99999"), "--connect"),
    ("qball-gcs", ("rtl", "--instance", "x"), "--instance"),
    ("qball-gcs", ("hold", "--sysid", "0"), "--sysid"),
    ("qball-gcs", ("mode", "ACRO"), "NAME"),
    ("qball-gcs", ("mode",), "NAME"),
    ("qball-gcs", ("orbit",), "RADIUS"),
    ("qball-gcs", ("orbit", "0"), "RADIUS"),
    ("qball-gcs", ("orbit", "inf"), "RADIUS"),
    ("qball-gcs", ("orbit", "1", "--around", "nan", "0"), "--around"),
    ("qball-gcs", ("orbit", "1", "--speed", "-1"), "--speed"),
    ("qball-gcs", ("orbit", "1", "--alt", "0"), "--alt"),
    ("qball-gcs", ("orbit", "1", "--yaw", "spin"), "--yaw"),
    # wind
    ("qball-gcs", ("wind",), "action is required"),
    ("qball-gcs", ("wind", "set"), "at least one of"),
    ("qball-gcs", ("wind", "set", "--speed", "-3"), "--speed"),
    ("qball-gcs", ("wind", "set", "--speed", "50"), "[0, 40] m/s"),
    ("qball-gcs", ("wind", "set", "--turbulence", "11"), "--turbulence"),
    ("qball-gcs", ("wind", "gust", "--peak", "41", "--dir", "0"), "--peak"),
    ("qball-gcs", ("wind", "gust", "--peak", "3"), "--dir"),
    # the SIM_GUST_RISE / SIM_GUST_HOLD ranges, before anything is sent (found by review)
    ("qball-gcs", ("wind", "gust", "--peak", "3", "--dir", "0", "--rise", "100"), "--rise"),
    ("qball-gcs", ("wind", "gust", "--peak", "3", "--dir", "0", "--hold", "1e6"), "--hold"),
    ("qball-gcs", ("wind", "gust", "--peak", "3", "--dir", "0", "--at", "1e12",
                   "--sim-timeout", "0.5"), "--at"),
    ("qball-gcs", ("wind", "gust", "--peak", "3", "--dir", "0", "--at", "+2e6",
                   "--sim-timeout", "0.5"), "[0, 1e+06] s"),
    ("qball-gcs", ("wind", "gust", "--peak", "3", "--dir", "0", "--delay", "2e6",
                   "--sim-timeout", "0.5"), "--delay"),
    ("qball-gcs", ("wind", "show", "--instance", "70000"), "--instance"),
    ("qball-gcs", ("param", "list", "--list-timeout", "0"), "--list-timeout"),
    ("qball-gcs", ("param", "get"), "NAME"),
    ("qball-gcs", ("param", "get", "A_NAME_LONGER_THAN_16", *LINK), "1 to 16 characters"),
    ("qball-gcs", ("param", "get", "MPC_\u00c4", *LINK), "1 to 16 characters, ASCII"),
    ("qball-gcs", ("param", "set", "MPC_XY_VEL_MAX"),
     "expected NAME VALUE pairs, got 1 word: MPC_XY_VEL_MAX"),
    ("qball-gcs", ("param", "set", "MPC_XY_VEL_MAX", "nan"), "finite number"),
    ("qball-gcs", ("param", "set", "A_NAME_LONGER_THAN_16", "1"), "1 to 16 characters"),
    ("qball-gcs", ("param", "save", "{dir}"), "is a directory"),
    ("qball-gcs", ("param", "load", "{missing}"), "missing.plan"),
    ("qball-gcs", ("param", "load", "{word.params}"), "word.params:1: MPC_XY_VEL_MAX: expected a number"),
    # monitor, report, signing; paper-flight moved to qball-paper-flight
    ("qball-gcs", ("monitor", "--rate", "0"), "--rate"),
    # a zenoh endpoint that can never be valid: refused while parsing (before: the processes
    # retried it every 2 s for ever, qball-stack exited 1 after starting the simulators;
    # found by review)
    ("qball-gcs", ("monitor", "--bus", "garbage"), "--bus"),
    ("qball-sitl", ("--zenoh", "garbage"), "--zenoh"),
    ("qball-autopilot", ("--zenoh", "garbage"), "--zenoh"),
    # a host that does not resolve is bad input (it was looked up on every telemetry send,
    # stalling the control loop; found by review)
    ("qball-autopilot", ("--out", "nohost.invalid:14550"), "--out: cannot resolve host"),
    ("qball-autopilot", ("--sitl", "nohost.invalid:4560"), "--sitl: cannot resolve host"),
    ("qball-stack", ("--out", "nohost.invalid:14550"), "--out: cannot resolve host"),
    ("qball-stack", ("--zenoh", "garbage"), "--zenoh"),
    ("qball-gcs", ("report", "{missing}"), "missing.plan"),
    ("qball-gcs", ("report", "{garbage.tlog}"), "garbage.tlog"),
    ("qball-gcs", ("report", "x.tlog", "--windows", "35:5"), "--windows"),
    # an output directory that cannot be made is refused before the log is read (after a
    # whole report before; found by review)
    ("qball-gcs", ("report", "{garbage.tlog}", "--out", "{a_file}"), "is not a directory"),
    ("qball-gcs", ("report", "{garbage.tlog}", "--out", "{a_file}/sub"), "cannot make"),
    ("qball-gcs", ("arm", "--connect", "udpout:nosuchhost.invalid:5000"), "cannot resolve host"),
    ("qball-gcs", ("paper-flight", "--free-ports"), "qball-paper-flight --free-ports"),
    ("qball-gcs", ("signing",), "action is required"),
    ("qball-gcs", ("signing", "keygen", "{a_file}"), "--force"),
    ("qball-gcs", ("signing", "show", "{bad.key}"), "bad.key"),
]


def run_script(script: str, args: list[str]) -> subprocess.CompletedProcess:
    """The console script through its entry point (``module:function`` of pyproject.toml),
    with ``sys.argv[0]`` its name, as the installed wrapper runs it."""
    module, func = SCRIPTS[script].split(":")
    code = (f"import sys; sys.argv[0] = {script!r}; from {module} import {func}; "
            f"sys.exit({func}())")
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=CASE_TIMEOUT_S, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def test_the_table_covers_every_script_and_every_qball_gcs_subcommand():
    assert {s for s, _, _ in CASES} == set(SCRIPTS) - NOT_HERE
    import argparse

    from gcs_tools.cli import build_parser

    def leaves(parser, path=()):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield path
            return
        for name, p in subs[0].choices.items():
            yield from leaves(p, path + (name,))
    wanted = set(leaves(build_parser()))
    covered = set()
    for script, args, _ in CASES:
        if script == "qball-gcs":
            for path in wanted:
                if tuple(args[:len(path)]) == path:
                    covered.add(path)
    assert wanted - covered == set(), f"qball-gcs subcommands without a bad-input case: " \
                                      f"{sorted(wanted - covered)}"


@pytest.fixture(scope="module")
def results(files, tmp_path_factory) -> dict[int, subprocess.CompletedProcess]:
    """Every case run once, a few at a time (each is a short-lived process that mostly waits
    for its imports), by index into CASES."""
    from concurrent.futures import ThreadPoolExecutor
    out_dir = tmp_path_factory.mktemp("outputs")

    def run(index: int) -> subprocess.CompletedProcess:
        script, args, _ = CASES[index]
        args = [files[a[1:a.index("}")]] + a[a.index("}") + 1:] if a.startswith("{") else a
                for a in args]
        args = [str(out_dir / f"{index}.plan") if a == "x.plan" else a for a in args]
        return run_script(script, args)
    with ThreadPoolExecutor(max_workers=4) as pool:
        return dict(zip(range(len(CASES)), pool.map(run, range(len(CASES)))))


@pytest.mark.parametrize(("index", "script", "args", "what"),
                         [(k, *case) for k, case in enumerate(CASES)],
                         ids=[f"{s} {' '.join(a)}"[:80] for s, a, _ in CASES])
def test_bad_input_exits_2_with_one_line_naming_it(index, script, args, what, results):
    r = results[index]
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == 2, f"exit {r.returncode}\nstdout: {r.stdout}\nstderr: {r.stderr}"
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{r.stderr}"
    assert what in lines[0], lines[0]
    assert "error" in lines[0], lines[0]


@pytest.mark.parametrize("script", ["qball-autopilot", "qball-autopilot-fleet"])
@pytest.mark.parametrize(("option", "file", "what"), [
    ("--params", "bad.params", ":1: unknown parameter 'NO_SUCH_PARAM'"),
    ("--signing-key", "bad.key", "")])
def test_a_bad_input_file_is_refused_before_the_kernels_compile(script, option, file, what,
                                                                 files, tmp_path):
    """On an empty kernel cache (a newcomer's first run) a bad ``--params`` or
    ``--signing-key`` file is refused at once: no "compiling" line, no minute of compiling
    before the error (found by review)."""
    module, func = SCRIPTS[script].split(":")
    code = (f"import sys; sys.argv[0] = {script!r}; from {module} import {func}; "
            f"sys.exit({func}())")
    r = subprocess.run([sys.executable, "-c", code, option, files[file]], cwd=REPO,
                       stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=CASE_TIMEOUT_S,
                       env=dict(os.environ, PYTHONUNBUFFERED="1",
                                NUMBA_CACHE_DIR=str(tmp_path / "empty_cache")))
    assert r.returncode == 2, r.stderr
    assert "compiling" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") \
        and f"{files[file]}{what}" in lines[0], r.stderr
