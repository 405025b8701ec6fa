"""A controller of the user's own (autopilot.control.external): loading ``module:Name`` and
``path/file.py:Name`` with a one-line refusal of anything else, the read-only views over the
flight core's arrays, the two command forms, and the example PD flying the paper's scenario
in-process next to Rbf."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from autopilot.control import layout as cl
from autopilot.control.external import (MotorCommands, ThrustAttitude, is_external,
                                        load_controller)
from autopilot.estimator import I_T, N_INPUT
from autopilot.external_core import ExternalFlightCore, controller_gains, make_flight_core
from autopilot.core import FlightCore
from qball_flights.inprocess import flight_verdict, fly_paper

REPO = Path(__file__).resolve().parents[2]
PD_FILE = REPO / "examples" / "controllers" / "pd_hover.py"
PD_SPEC = f"{PD_FILE}:PD"


def test_the_example_loads_by_file_and_by_module(monkeypatch):
    assert load_controller(PD_SPEC).name == "pd"
    monkeypatch.chdir(REPO)  # as ``python -m`` from the checkout: the module under it
    assert load_controller("examples.controllers.pd_hover:PD").name == "pd"
    assert is_external(PD_SPEC) and not is_external("rbf")
    assert isinstance(make_flight_core(PD_SPEC, controller_gains(PD_SPEC)), ExternalFlightCore)
    built_in = make_flight_core("adp", controller_gains("adp"))
    assert type(built_in) is FlightCore and built_in.gains.get("CTL_VARIANT") == 1


def test_a_controller_file_loads_as_python_runs_it_once_per_process(tmp_path, monkeypatch):
    """``path/file.py:Name`` imports a helper beside it (its folder on ``sys.path``, as
    ``python file.py`` has it; it failed from any other folder), and is loaded once per
    process as a module is: its module state carries over from one flight to the next, as a
    ``module:Name``'s does (it was run again for every flight); two files of the same name in
    two folders stay two modules."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / f"helper_{d}.py").write_text(f"LABEL = {d!r}\n")
        (tmp_path / d / "ctl.py").write_text(
            f"from helper_{d} import LABEL\nCOUNT = [0]\n"
            "class C:\n    name = LABEL\n    def __init__(self):\n        COUNT[0] += 1\n"
            "    def reset(self, p): pass\n    def step(self, t, e, r, dt): return None\n")
    monkeypatch.chdir(tmp_path.parent)  # elsewhere: not the controller's folder
    first = load_controller(f"{tmp_path / 'a' / 'ctl.py'}:C")
    again = load_controller(f"{tmp_path / 'a' / 'ctl.py'}:C")
    other = load_controller(f"{tmp_path / 'b' / 'ctl.py'}:C")
    assert (first.name, other.name) == ("a", "b")
    mod_a, mod_b = sys.modules[type(first).__module__], sys.modules[type(other).__module__]
    assert type(again) is type(first) and mod_a.COUNT == [2] and mod_b.COUNT == [1]


def _write(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("make_spec, what", [
    (lambda d: "json:nope", "has no 'nope'"),
    (lambda d: "json:JSONDecoder", "missing name (str), reset, step"),
    (lambda d: "no_such_module_q:Ctl", "No module named 'no_such_module_q'"),
    (lambda d: "rbf", "is a built-in"),
    (lambda d: "pid", "bks, adp, rbf or module:Name"),
    (lambda d: "json:", "bks, adp, rbf or module:Name"),
    (lambda d: f"{d}/missing.py:C", "no controller module file"),
    (lambda d: _write(d, "broken.py", "def (:\n") + ":C", "SyntaxError"),
    (lambda d: _write(d, "raises.py", "class C:\n    def __init__(self):\n"
                      "        raise RuntimeError('no\\nsecond line')\n") + ":C",
     "C() failed: RuntimeError: no"),
    (lambda d: _write(d, "nostep.py", "class C:\n    name = 'c'\n"
                      "    def reset(self, p): pass\n") + ":C", "missing step"),
])
def test_a_bad_controller_is_refused_in_one_line(tmp_path, make_spec, what):
    spec = make_spec(tmp_path)
    with pytest.raises(ValueError) as exc:
        load_controller(spec)
    msg = str(exc.value)
    assert what in msg and "\n" not in msg


class _Recorder:
    """Records its calls; commands fixed motor values (some outside [0, 1])."""

    name = "recorder"

    def __init__(self):
        self.resets: list[dict] = []
        self.steps: list[tuple] = []

    def reset(self, params):
        self.resets.append(dict(params))

    def step(self, t_s, est, ref, dt_s):
        self.steps.append((t_s, est.pos_enu_m.copy(), ref.pos_enu_m.copy(), dt_s))
        self.est, self.ref = est, ref
        return MotorCommands(1.5, -0.2, 0.25, 0.5)


def _truth_core(ctrl) -> ExternalFlightCore:
    return ExternalFlightCore(ctrl, controller_gains("pd:X"), 250.0, use_estimator=False)


def test_views_read_the_arrays_and_motor_commands_are_clipped():
    ctrl = _Recorder()
    core = _truth_core(ctrl)
    S = np.zeros(N_INPUT)
    R = np.zeros(cl.N_REF)
    core.E[cl.E_POS:cl.E_POS + 3] = (1.0, 2.0, 3.0)
    R[cl.R_POS:cl.R_POS + 3] = (1.5, 2.0, 2.0)
    S[I_T] = 0.5
    assert core.step(S, R, armed=False) and list(core.u) == [0.0] * 4 and not ctrl.resets
    assert core.step(S, R, armed=True)
    assert list(core.u) == [1.0, 0.0, 0.25, 0.5]
    assert core.D[cl.D_SAT] == 1.0
    assert np.allclose(core.D[cl.D_ERR:cl.D_ERR + 3], (0.5, 0.0, -1.0))
    t_s, pos, ref_pos, dt_s = ctrl.steps[0]
    assert t_s == 0.5 and dt_s == pytest.approx(1 / 250) and list(pos) == [1.0, 2.0, 3.0]
    assert list(ref_pos) == [1.5, 2.0, 2.0]
    # views, not copies: they follow the core's arrays, and cannot write them
    core.E[cl.E_POS] = 7.0
    assert ctrl.est.pos_enu_m[0] == 7.0
    with pytest.raises(ValueError):
        ctrl.est.pos_enu_m[0] = 0.0
    with pytest.raises(ValueError):
        ctrl.ref.vel_enu_m_s[0] = 0.0
    # reset once before the first armed step, again after a disarm, with the parameters
    core.step(S, R, armed=True)
    assert len(ctrl.resets) == 1 and ctrl.resets[0]["VEH_MASS"] == pytest.approx(1.8)
    core.step(S, R, armed=False)
    core.step(S, R, armed=True)
    assert len(ctrl.resets) == 2


def test_a_level_hover_command_gives_equal_motors_and_a_wrong_type_is_named():
    class Hover:
        name = "hover"

        def reset(self, params):
            self.t = params["MOT_MT"] * 2.0  # half of the four rotors' thrust

        def step(self, t_s, est, ref, dt_s):
            return ThrustAttitude(self.t, 0.0, 0.0, 0.0)

    core = _truth_core(Hover())
    core.step(np.zeros(N_INPUT), np.zeros(cl.N_REF), armed=True)
    assert np.allclose(core.u, core.u[0]) and 0.0 < core.u[0] <= 1.0
    assert core.D[cl.D_THRUST] == pytest.approx(2.0 * core.gains.get("MOT_MT"))

    class Wrong(Hover):
        def step(self, t_s, est, ref, dt_s):
            return (0.5, 0.5, 0.5, 0.5)

    wrong = _truth_core(Wrong())
    wrong.step(np.zeros(N_INPUT), np.zeros(cl.N_REF), armed=True)
    assert wrong.take_controller_fault() == ("controller 'hover': step() returned tuple, not "
                                             "MotorCommands or ThrustAttitude")


class _FailsAt:
    """Hovers (thrust + level attitude) until step ``k``, then fails as ``how`` says."""

    name = "fails"

    def __init__(self, how, k=3):
        self.how, self.k, self.n, self.resets = how, k, 0, 0

    def reset(self, params):
        self.resets += 1
        self.t = params["MOT_MT"] * 2.0

    def step(self, t_s, est, ref, dt_s):
        self.n += 1
        if self.n < self.k:
            return ThrustAttitude(self.t, 0.0, 0.0, 0.0)
        return self.how(self)


def _raise(c):
    raise ZeroDivisionError("a bug in the user's code")


@pytest.mark.parametrize("how, why", [
    (_raise, "step() raised ZeroDivisionError: a bug in the user's code"),
    (lambda c: ThrustAttitude(float("nan"), 0.0, 0.0, 0.0),
     "ThrustAttitude.thrust_n = nan: not a finite number"),
    (lambda c: ThrustAttitude(c.t, float("inf"), 0.0, 0.0),
     "ThrustAttitude.roll_rad = inf: not a finite number"),
    (lambda c: MotorCommands(0.5, 0.5, float("inf"), 0.5),
     "MotorCommands.u3 = inf: not a finite number"),
    (lambda c: MotorCommands(0.5, 0.5, float("nan"), 0.5),
     "MotorCommands.u3 = nan: not a finite number"),
    (lambda c: ThrustAttitude(np.array([c.t, c.t]), 0.0, 0.0, 0.0),
     "ThrustAttitude.thrust_n = array("),
    (lambda c: None, "step() returned NoneType, not MotorCommands or ThrustAttitude"),
    # sys.exit() in a controller ended the autopilot in flight, armed (found by review)
    (lambda c: sys.exit(3), "step() raised SystemExit: 3"),
    # float() takes a string and a bool: not the finite numbers a command is made of
    (lambda c: MotorCommands("0.5", 0.5, 0.5, 0.5), "MotorCommands.u1 = '0.5': not a number"),
    (lambda c: MotorCommands(0.5, True, 0.5, 0.5), "MotorCommands.u2 = True: not a number"),
])
def test_a_failing_controller_never_reaches_the_motors_the_built_in_flies(how, why):
    # a user's controller that raises or returns no finite command: the compiled cascade of
    # the paper's controller flies from that step on (finite motors, not cut), the fault is
    # told once, and the next arming after a disarm is the user's controller's again
    ctrl = _FailsAt(how)
    core = _truth_core(ctrl)
    S, R = np.zeros(N_INPUT), np.zeros(cl.N_REF)
    core.E[cl.E_POS + 2] = 2.0
    R[cl.R_POS + 2] = 2.0
    for _ in range(2):
        core.step(S, R, armed=True)
        assert core.take_controller_fault() is None
    hover_u = core.u.copy()
    core.step(S, R, armed=True)
    fault = core.take_controller_fault()
    assert fault is not None and fault.startswith("controller 'fails': ") and why in fault
    assert core.take_controller_fault() is None and core.fault == fault
    assert np.isfinite(core.u).all() and core.u.min() > 0.2  # flown, not cut
    assert np.allclose(core.u, hover_u, atol=0.1)   # the built-in holds it level
    n = ctrl.n
    for _ in range(3):
        core.step(S, R, armed=True)
        assert np.isfinite(core.u).all() and core.take_controller_fault() is None
    assert ctrl.n == n  # the user's controller is not asked again in this flight
    core.step(S, R, armed=False)
    assert core.fault is None and list(core.u) == [0.0] * 4
    ctrl.n = 0
    core.step(S, R, armed=True)
    assert ctrl.n == 1 and ctrl.resets == 2 and core.take_controller_fault() is None


def test_a_controller_whose_reset_raises_is_a_fault_too():
    class BadReset(_FailsAt):
        def reset(self, params):
            raise KeyError("MY_KP")

    core = _truth_core(BadReset(_raise))
    core.step(np.zeros(N_INPUT), np.zeros(cl.N_REF), armed=True)
    assert "reset() raised KeyError: 'MY_KP'" in core.take_controller_fault()
    assert np.isfinite(core.u).all()


def test_an_in_process_flight_of_a_failing_controller_is_a_failed_flight():
    ctrl = "tests.unit.test_external_controller:_FailsLate"
    flight = fly_paper(ctrl, "weak", 0, duration_s=4.0)
    assert flight.log.error is not None and "step() raised ZeroDivisionError" in flight.log.error
    assert flight.log.error.startswith("controller fault at t = 2.0")
    assert flight.metrics["diverged"] is False and flight.metrics["controller_fault"] is True
    assert np.isfinite(flight.log.state).all()   # the built-in flew it on
    # judged a failed flight, named for what happened (not "diverged")
    verdict = flight_verdict({**flight.metrics, "error": flight.log.error})
    assert verdict.failed and verdict.reasons[0] == flight.log.error, verdict


class _FailsLate(_FailsAt):
    def __init__(self):
        super().__init__(_raise, k=int(2.0 * 250) + 1)


def test_the_pd_example_flies_the_paper_and_rbf_beats_it_in_x_and_y():
    """Strong wind, seed 0, the same sensors, estimator, reference and seed for both. The PD
    (no integral, no disturbance estimate, no swing feedback) measures X 0.134, Y 0.092,
    Z 0.016 m mean |error| over [5, 35] s and 14.8 deg largest swing; Rbf X 0.028, Y 0.019 m.
    The bounds keep margin over the PD's numbers; the verdict must not fail."""
    pd = fly_paper(PD_SPEC, "strong", 0)
    rbf = fly_paper("rbf", "strong", 0)
    m, r = pd.metrics, rbf.metrics
    assert pd.controller == PD_SPEC and not m["diverged"]
    assert not flight_verdict(m).failed, flight_verdict(m).reasons
    assert m["mean_abs_err_x_5_35_m"] < 0.2 and m["mean_abs_err_y_5_35_m"] < 0.15
    assert m["mean_abs_err_z_5_35_m"] < 0.03 and m["swing_max_5_35_deg"] < 25.0
    for ax in "xy":
        assert r[f"mean_abs_err_{ax}_5_35_m"] < 0.5 * m[f"mean_abs_err_{ax}_5_35_m"], ax
    # the README's figures ("Bring your own controller"), to their last digit
    for metrics, figures in ((m, (0.134, 0.092, 0.016)), (r, (0.028, 0.019, 0.0007))):
        for ax, fig in zip("xyz", figures):
            digits = len(f"{fig}".split(".")[1])
            assert metrics[f"mean_abs_err_{ax}_5_35_m"] == pytest.approx(
                fig, abs=0.5 * 10 ** -digits), (ax, metrics[f"mean_abs_err_{ax}_5_35_m"], fig)
    # same seed, same flight: the Python path of a controller of one's own is deterministic
    again = fly_paper(PD_SPEC, "strong", 0, duration_s=8.0)
    assert np.array_equal(again.log.state, pd.log.state[:len(again.log.state)])


def test_a_misspelt_controller_name_names_both_forms():
    with pytest.raises(ValueError, match=r"bks, adp, rbf or module:Name .*got 'rbff'"):
        fly_paper("rbff", "weak", 0, duration_s=1.0)
