"""The simulated flight battery the GCS link reports (SYS_STATUS, BATTERY_STATUS), as PX4's
SITL simulates one: the simulator has no electrical model, so the charge is a function of the
time armed, nothing else, and nothing in the flight depends on it (no thrust sag, no
low-battery failsafe).

While armed the charge falls linearly from full to empty in ``drain_s`` of sim time
(``SIM_BAT_DRAIN``; 0: it never falls) and stops at ``min_frac`` (``SIM_BAT_MIN_PCT``); it is
full again when disarmed. The pack has ``n_cells`` LiPo cells in series (``BAT1_N_CELLS``;
the QBall2 flies on 3-cell packs), each at a voltage linear in the charge between
:data:`CELL_V_EMPTY` and :data:`CELL_V_CHARGED` (PX4's BAT1_V_EMPTY and BAT1_V_CHARGED
defaults). Current and consumed charge are not modelled (reported unknown). Sim time is the
only clock, so a flight reports the same battery at any speed.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CELL_V_EMPTY", "CELL_V_CHARGED", "BatteryState", "battery_state"]

#: cell voltage of an empty and of a full cell, V
CELL_V_EMPTY = 3.6
CELL_V_CHARGED = 4.05


@dataclass(frozen=True)
class BatteryState:
    remaining_frac: float  # 0..1
    cell_v: float  # voltage of each cell, V
    n_cells: int

    @property
    def voltage_v(self) -> float:
        return self.cell_v * self.n_cells


def battery_state(armed_s: float, drain_s: float, min_frac: float, n_cells: int) -> BatteryState:
    """The battery after ``armed_s`` of sim time armed (0 while disarmed)."""
    frac = 1.0 if drain_s <= 0.0 else max(min_frac, 1.0 - max(armed_s, 0.0) / drain_s)
    frac = min(1.0, max(0.0, frac))
    return BatteryState(frac, CELL_V_EMPTY + frac * (CELL_V_CHARGED - CELL_V_EMPTY), n_cells)
