"""The in-process flights as the packages above this one use them.

``qball_experiments`` (experiments, campaigns) and ``qball_faults`` (the fuzz campaign's
reference flight) import neither the simulator nor the autopilot: what they need of them comes
through here (the controller variants and their gains, the simulator's config error, the paper
flight and its reference trajectory, its metrics and the time series of the paper's figures,
and the loader of a controller of the user's own, ``module:Name``, which raises ValueError
with a one-line reason when it cannot be imported or does not implement the interface, and
its module file's source, for a campaign's flight identity).
"""
from __future__ import annotations

import numpy as np

from autopilot.control import layout as cl
from autopilot.control.external import (controller_file, controller_source, load_controller,
                                        load_problem_elsewhere)
from autopilot.control.params import variant_gains
from autopilot.external_core import controller_gains
from autopilot.trajectory import paper_reference_array
from gcs_tools.verdict import rope_loaded
from qball_common.controllers import CONTROLLERS
from qball_flights.inprocess import PaperFlight, flight_metrics, fly_paper, paper_config
from sitl.params import ConfigError

__all__ = ["CONTROLLERS", "ConfigError", "PaperFlight", "controller_gains", "controller_file",
           "controller_source", "flight_metrics",
           "fly_paper", "load_controller", "load_problem_elsewhere", "paper_config", "paper_reference_array", "plot_arrays", "variant_gains"]

#: Controller variants, in the paper's table order ("bks", "adp", "rbf").


def plot_arrays(flight: PaperFlight) -> dict[str, np.ndarray]:
    """The few time series the figures need, from one flight. The swing angles are NaN while
    the rope carries no load (slack, or the payload on the ground: angles undefined)."""
    lg = flight.log
    swing = lg.swing_angles_rad
    swing[~rope_loaded(lg.aux)] = np.nan
    return {
        "t_s": lg.t_s.copy(),
        "pos_enu_m": lg.pos_enu_m.copy(),
        "payload_pos_enu_m": lg.payload_pos_enu_m.copy(),
        "ref_pos_enu_m": flight.reference[:, 0:3].copy(),
        "ref_yaw_rad": flight.reference[:, 9].copy(),
        "euler_rpy_rad": lg.euler_rpy_rad,
        "euler_setpoint_rpy_rad": flight.diag[:, cl.D_EUL_D:cl.D_EUL_D + 3].copy(),
        "swing_angles_rad": swing,
    }
