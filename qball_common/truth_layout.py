"""The truth record of a flight: index layout of the state vector ``X`` and the auxiliary
output ``AUX`` (flat float64 arrays).

The simulator's kernels write these arrays (:mod:`sitl.layout` re-exports the names); the truth
log (:mod:`qball_common.truthlog`), flight logs (:mod:`qball_common.flightlog`), metrics and reports
read them, so every reader has the format without importing the simulator. Frames and units
follow the README "Conventions" section: world ENU (z up), body FLU, SI units, quaternions
scalar-first ``[w, x, y, z]`` rotating body to world. The offsets are generated from the tables
below (:mod:`qball_common.layouts`) as plain ints, which numba reads as compile-time constants.
"""
from qball_common.layouts import Field, Layout

STATE = Layout("X", "X_", "N_STATE", "State vector", (
    Field("POS", 3, "m", "world ENU", "vehicle position"),
    Field("VEL", 3, "m/s", "world ENU", "vehicle velocity"),
    Field("QUAT", 4, "", "body FLU -> world ENU", "attitude quaternion [w, x, y, z]"),
    Field("OMEGA", 3, "rad/s", "body FLU", "body rates p, q, r"),
    Field("THRUST", 4, "N", "", "rotor thrusts T1..T4 (first-order motor lag state)"),
    Field("PPOS", 3, "m", "world ENU", "payload position"),
    Field("PVEL", 3, "m/s", "world ENU", "payload velocity"),
    Field("STEP", 1, "", "", "physics step counter k (sim time t = k * dt); exact integer "
          "stored as float"),
))
STATE.export(globals())
N_DYN = STATE.offsets["X_STEP"]  # entries integrated by RK4 (everything before the step counter)

AUX = Layout("AUX", "A_", "N_AUX", "Auxiliary output (written by the kernel after every step)", (
    Field("WIND", 3, "m/s", "world ENU", "wind velocity at the vehicle (mean + turbulence + "
          "gusts)"),
    Field("TENSION", 1, "N", "", "rope tension at the end of the step (0 when slack)"),
    Field("TAUT", 1, "", "", "1.0 when the rope is taut"),
    Field("CONTACT", 1, "", "", "1.0 when the vehicle touches the ground"),
    Field("PCONTACT", 1, "", "", "1.0 when the payload touches the ground"),
    Field("ACCEL", 3, "m/s^2", "world ENU", "vehicle acceleration (for the IMU: specific force "
          "= a + g e_z)"),
    Field("MEAN_WIND", 3, "m/s", "world ENU", "mean wind (no turbulence, no gust)"),
    Field("NORMAL", 1, "N", "", "ground normal force on the vehicle"),
))
AUX.export(globals())

__doc__ = (__doc__ or "") + "\n" + STATE.summary() + "\n" + AUX.summary()
