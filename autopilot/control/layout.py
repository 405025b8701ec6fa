"""Index layout of the flat arrays the compiled control laws work on.

Frames and units: world ENU (z up), body FLU, SI, Euler angles Z-Y-X (roll, pitch, yaw) as in
the paper's eq. (1); swing angles (alpha, beta) as in MODEL.md (n = (sb, sa cb, -ca cb)).

Each array is one table (:mod:`qball_common.layouts`) from which its offsets and size are
generated as plain module-level ints, which numba reads as compile-time constants. The gains
``G`` are the table ``CONTROL_PARAMS`` of :mod:`autopilot.control.params`.
"""
from qball_common.layouts import Field, Layout

ESTIMATE = Layout("E", "E_", "N_EST", "Estimate (input)", (
    Field("POS", 3, "m", "world ENU", "position"),
    Field("VEL", 3, "m/s", "world ENU", "velocity"),
    Field("EUL", 3, "rad", "Z-Y-X", "roll, pitch, yaw"),
    Field("OMEGA", 3, "rad/s", "body FLU", "body rates"),
    Field("ALPHA", 1, "rad", "rope swing", "swing angle alpha"),
    Field("BETA", 1, "rad", "rope swing", "swing angle beta"),
    Field("ALPHA_D", 1, "rad/s", "rope swing", "alpha'"),
    Field("BETA_D", 1, "rad/s", "rope swing", "beta'"),
    Field("TAUT", 1, "", "", "1.0 when the rope is taut (payload hanging)"),
    Field("ACC", 3, "m/s^2", "world ENU", "acceleration: the IMU specific force in the world "
          "frame, bias-corrected, gravity removed (the vertical disturbance observer's "
          "measurement)"),
    Field("ROPE", 1, "", "", "rope state: 0 payload on the ground, 1 taut, 2 slack (the swing "
          "angles mean nothing unless 1)"),
    Field("PAY_M", 1, "kg", "", "payload mass the cascade uses (autopilot.payload_id)"),
    Field("PAY_L", 1, "m", "", "rope length the cascade uses (0: not given, the PAY_MASS / "
          "PAY_ROPE_LEN parameters)"),
))
ESTIMATE.export(globals())

REFERENCE = Layout("R", "R_", "N_REF", "Reference (input)", (
    Field("POS", 3, "m", "world ENU", "position"),
    Field("VEL", 3, "m/s", "world ENU", "velocity"),
    Field("ACC", 3, "m/s^2", "world ENU", "acceleration"),
    Field("YAW", 1, "rad", "", "yaw"),
))
REFERENCE.export(globals())

DIAG = Layout("D", "D_", "N_DIAG", "Diagnostics (output)", (
    Field("ERR", 3, "m", "world ENU", "position error r_d - r"),
    Field("DHAT", 6, "m/s^2, rad/s^2", "", "disturbance estimates x, y, z, roll, pitch, yaw"),
    Field("WNORM", 6, "", "", "|W| of each RBF network"),
    Field("SAT", 1, "", "", "1.0 while any limit (motor, tilt, acceleration) is active"),
    Field("EUL_D", 3, "rad", "Z-Y-X", "roll, pitch, yaw setpoint"),
    Field("THRUST", 1, "N", "", "collective thrust"),
    Field("TAU", 3, "N m", "body FLU", "body torque command"),
    Field("SWING_ACC", 2, "m/s^2", "world ENU", "swing feedback acceleration x, y"),
    Field("PAY", 2, "kg, m", "", "payload mass and rope length the cascade used"),
))
DIAG.export(globals())

N_NODES = 9  # nodes of each RBF network
CSTATE = Layout("C", "C_", "N_CSTATE", "Controller state", (
    Field("GAMMA", 3, "m s", "world ENU", "position error integrals"),
    Field("DHAT", 6, "", "", "adp estimates (x, y, z, roll, pitch, yaw)"),
    Field("W", 6 * N_NODES, "", "", f"RBF weights, 6 networks x {N_NODES} nodes"),
    Field("GAMMA_ATT", 3, "rad s", "", "attitude integrals"),
    Field("CF", 4, "rad, rad/s", "", "command filter: roll (value, rate), pitch (value, rate)"),
    Field("LP", 2, "rad", "", "swing washout low-pass states (alpha, beta)"),
    Field("THAT", 4, "N", "", "internal motor model thrusts"),
    Field("SAT", 1, "", "", "limit flag of the previous step"),
    Field("INIT", 1, "", "", "0 until the first step initialised the filters"),
    Field("DOB", 2, "m/s^2", "world ENU", "z disturbance observer: expected a_z, estimate"),
    Field("HO_PREV", 4, "m/s, m/s^2", "world ENU", "reference hand-off: the previous step's "
          "reference velocity x, y and acceleration x, y"),
    Field("HO", 12, "m, m/s, m/s^2", "world ENU", "reference hand-off: offset (value, rate, "
          "acceleration) of the tracked reference, 2 shaper halves x (x, y)"),
    Field("HO_HOLD", 1, "s", "", "reference hand-off: time until the second shaper half starts"),
    Field("SWG_FADE", 2, "", "", "swing fade: factor of the swing feedback (1 on, 0 faded out), "
          "low-passed share of steps with a limit active"),
))
CSTATE.export(globals())

__doc__ = (__doc__ or "") + "".join("\n" + t.summary() for t in (ESTIMATE, REFERENCE, DIAG,
                                                                    CSTATE))
