"""Index layout of the autopilot's own flat arrays: the sensor input ``S`` (``I_*``, the
simulator's sensor frame as the HIL link decodes it), the estimator's state ``ES`` (``ES_*``)
with its history rows (``H_*``) and gains ``Q`` (``Q_*``), and the HIL link codec tables
(``K_*``, ``F_*``). The control laws' arrays are in :mod:`autopilot.control.layout`.

Each array is one table (:mod:`qball_common.layouts`) from which its offsets and size are
generated as plain module-level ints, which numba reads as compile-time constants.
"""
from qball_common.layouts import Field, Layout
from qball_common.sensor_frame import SENSOR_FIELDS

# --- sensor input layout: the simulator's sensor frame (qball_common.sensor_frame) ---
INPUT = Layout("S", "I_", "N_INPUT", "Sensor input (the simulator's sensor frame, as decoded)",
               SENSOR_FIELDS)
INPUT.export(globals())

# --- estimate history ring: one row per control step ---
HIST_ROWS = 64
HIST_ROW = Layout("history row", "H_", "HIST_W", "Estimate history row", (
    Field("T", 1, "s", "", "time of the estimate (-1: empty row)"),
    Field("POS", 3, "m", "world ENU", "position"),
    Field("QUAT", 4, "", "body FLU -> world ENU", "attitude [w, x, y, z]"),
    Field("ALPHA", 1, "rad", "rope swing", "swing alpha"),
    Field("BETA", 1, "rad", "rope swing", "swing beta"),
))
HIST_ROW.export(globals())

# --- estimator state ---
ESTATE = Layout("ES", "ES_", "N_ESTATE", "Estimator state", (
    Field("POS", 3, "m", "world ENU", "position"),
    Field("VEL", 3, "m/s", "world ENU", "velocity"),
    Field("Q", 4, "", "body FLU -> world ENU", "attitude [w, x, y, z]"),
    Field("GB", 3, "rad/s", "body FLU", "gyro bias"),
    Field("AB", 3, "m/s^2", "world ENU", "accelerometer bias expressed in the world frame"),
    Field("SW", 4, "rad, rad/s", "rope swing", "alpha, beta, alpha', beta'"),
    Field("MOC_T", 1, "s", "", "time of the last mocap sample used"),
    Field("INIT", 1, "", "", "1.0 once initialised from the first mocap sample"),
    Field("T", 1, "s", "", "time of the last step"),
    Field("TAUT", 1, "", "", "1.0 while the rope counts as taut"),
    Field("HIDX", 1, "", "", "next history row"),
    Field("LAST_MOC_WALL", 1, "s", "", "sim time at which the last new mocap sample arrived"),
    Field("SWB", 2, "rad/s^2", "rope swing", "swing angular-acceleration bias (alpha, beta): "
          "payload drag"),
    Field("ROPE", 1, "", "", "rope state: 0 payload on the ground, 1 taut, 2 slack (payload "
          "off the ground, closer than the rope length)"),
    Field("PID_L", 1, "m", "", "rope length in use (0: none yet; autopilot.payload_id)"),
    Field("PID_M", 1, "kg", "", "payload mass in use"),
    Field("PID_LSUM", 2, "m, 1", "", "rope length estimator: weighted sum of |p - r|, weight"),
    Field("PID_MSUM", 2, "kg (m/s^2)^2, (m/s^2)^2", "", "payload mass estimator: weighted "
          "sums x y and x x of the vertical force balance"),
    Field("PID_TAUT_T", 1, "s", "", "time the rope has been taut without a break"),
    Field("HIST", HIST_ROWS * HIST_ROW.size, "", "",
          f"history ring: {HIST_ROWS} rows of H_* (see the history row)"),
))
ESTATE.export(globals())

# --- estimator gains (array Q) ---
QGAINS = Layout("Q", "Q_", "N_QGAIN", "Estimator gains", (
    Field("W_POS", 1, "rad/s", "", "position observer bandwidth"),
    Field("W_ATT", 1, "rad/s", "", "attitude correction bandwidth"),
    Field("W_GB", 1, "rad/s", "", "gyro bias bandwidth"),
    Field("W_SW", 1, "rad/s", "", "swing observer bandwidth"),
    Field("L", 1, "m", "", "rope length for the swing model"),
    Field("G", 1, "m/s^2", "", "gravity"),
    Field("TAUT_Z", 1, "m", "", "payload marker above this height counts as lifted"),
))
QGAINS.export(globals())
# --- HIL link codec tables (autopilot.hilframe) ---
LINK_INTS = Layout("K", "K_", "N_K", "HIL link integer table: link state, then constants", (
    Field("FT", 1, "us", "", "frame_time_usec"),
    Field("HAVE_FT", 1, "", "", "0: None, 1: K_FT, 2: a value only Python holds (beyond int64 "
          "or not an int)"),
    Field("MOCAP_US", 1, "us", "", "time of the newest motion-capture sample taken (-1: none)"),
    Field("MOCAP_PY", 1, "", "", "1: the newest mocap time is a value only Python holds"),
    Field("NEW_STREAM", 1, "", "", "1: a HEARTBEAT went out since the last frame was taken"),
    Field("TRUTH_A", 1, "", "", "the last HIL_STATE_QUATERNION taken by the last call: "
          "data[A:B], start"),
    Field("TRUTH_B", 1, "", "", "end of that slice"),
    Field("ID", 4, "", "", "message ids: HIL_SENSOR, ATT_POS_MOCAP, DEBUG_VECT, "
          "HIL_STATE_QUATERNION"),
    Field("EXTRA", 4, "", "", "their crc_extra"),
    Field("NAME", 10, "", "", "the DEBUG_VECT name of the payload vector, zero-padded bytes"),
    Field("SYSID", 1, "", "", "our system id (HIL_ACTUATOR_CONTROLS)"),
    Field("COMPID", 1, "", "", "our component id"),
    Field("ACT_ID", 1, "", "", "HIL_ACTUATOR_CONTROLS message id"),
    Field("ACT_EXTRA", 1, "", "", "its crc_extra"),
    Field("SEQ", 1, "", "", "per call of encode_actuators: sequence number"),
    Field("MODE", 1, "", "", "and mode (MAV_MODE_FLAG_SAFETY_ARMED or 0)"),
))
LINK_INTS.export(globals())

LINK_FLOATS = Layout("F", "F_", "N_F", "HIL link float table: plausibility limits, then state", (
    Field("ACC_L1", 1, "m/s^2", "", "ACC_L1_MAX_M_S2"),
    Field("GYRO_L1", 1, "rad/s", "", "GYRO_L1_MAX_RAD_S"),
    Field("POS2", 1, "m^2", "", "MOCAP_POS_MAX_M ** 2 (as the Python rule computes it)"),
    Field("PAY", 1, "m", "", "PAYLOAD_VEC_MAX_M"),
    Field("MOCAP_POS", 3, "m", "world ENU", "state: position of the last mocap sample taken"),
))
LINK_FLOATS.export(globals())

__doc__ = (__doc__ or "") + "".join("\n" + t.summary() for t in (INPUT, ESTATE, HIST_ROW,
                                                                    QGAINS,
                                                                    LINK_INTS, LINK_FLOATS))
