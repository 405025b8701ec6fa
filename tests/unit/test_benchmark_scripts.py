"""Every benchmark script the docs name runs: ``--help`` imports it and prints its usage (a
script that imported a module moved elsewhere failed on its first line, and the docs' command
with it)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = sorted(p.name for p in (REPO / "benchmarks").glob("*.py"))


def test_the_benchmarks_are_found():
    assert "vertical_channel.py" in SCRIPTS and len(SCRIPTS) >= 10


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_benchmark_script_answers_help(script):
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / script), "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage:" in r.stdout, r.stdout[-2000:]


def test_the_flight_breakdown_replays_the_flight_it_times():
    """flight_breakdown.py times the paper flight's parts replayed on their own: each replay
    must end where the recorded flight ended (it exits with an error otherwise), and it prints
    every part with its time and its share of the physics kernel."""
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "flight_breakdown.py"),
                        "--repeats", "1", "--duration-s", "6", "--no-pin"], cwd=REPO,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ms = {}
    for line in r.stdout.splitlines():
        m = re.fullmatch(r"  (.+?)\s+([0-9.]+) ms\s+([0-9.]+)", line)
        if m:
            ms[m.group(1)] = float(m.group(2))
    assert set(ms) >= {"noise", "physics", "sensors", "flight core", "fly_paper"}, r.stdout
    assert all(v > 0.0 for k, v in ms.items() if k != "sensors"), r.stdout
    assert "noise + physics + sensors alone" in r.stdout, r.stdout
