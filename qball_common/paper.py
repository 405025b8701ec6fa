"""The paper's scenario and its published numbers, for every package that flies or reports it.

The in-process flights (``qball_flights.inprocess``) fly this scenario; the reports
(``gcs_tools``) and the experiments (``qball_experiments``) compare with the paper's tables and
draw its figures. Wind levels are the mean wind speed in m/s; times are flight time in s (t = 0
at the start of the take-off); errors are mean |r_d - r| per world ENU axis in m.
"""
from __future__ import annotations

__all__ = ["PAPER_DURATION_S", "PAPER_MEAN_ABS_ERR_M", "PAPER_TABLES", "WIND_LEVELS_M_S",
           "WIND_ONSET_S"]

#: The scenario's wind levels, mean wind speed (m/s); "none" has no paper numbers.
WIND_LEVELS_M_S = {"none": 0.0, "weak": 4.4, "strong": 6.7}
#: Length of the paper's flight, s.
PAPER_DURATION_S = 35.0
#: Flight time at which the mean wind starts, s.
WIND_ONSET_S = 15.0

#: The paper's "average error" (m), Tables 2 (X), 3 (Y) and 4 (Z): axis -> wind -> controller.
PAPER_MEAN_ABS_ERR_M: dict[str, dict[str, dict[str, float]]] = {
    "x": {"weak": {"bks": 0.1062, "adp": 0.0536, "rbf": 0.0489},
          "strong": {"bks": 0.1878, "adp": 0.1156, "rbf": 0.0962}},
    "y": {"weak": {"bks": 0.0668, "adp": 0.0181, "rbf": 0.0168},
          "strong": {"bks": 0.3190, "adp": 0.1355, "rbf": 0.0596}},
    "z": {"weak": {"bks": 0.0022, "adp": 0.0010, "rbf": 0.0008},
          "strong": {"bks": 0.0047, "adp": 0.0016, "rbf": 0.0011}},
}
PAPER_TABLES = {"x": "Table 2", "y": "Table 3", "z": "Table 4"}
