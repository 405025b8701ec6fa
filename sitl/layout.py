"""Index layout of the flat float64 arrays that the compiled physics kernels work on.

The kernels in :mod:`sitl.dynamics` take flat arrays so that numba can compile them with no
Python objects in the hot loop; everything around them is typed (see :mod:`sitl.params` and
:mod:`sitl.simulation`). Frames and units follow the README "Conventions" section: world ENU
(z up), body FLU, SI units, quaternions scalar-first ``[w, x, y, z]`` rotating body to world.

Each array is one table (:mod:`qball_common.layouts`) from which its offsets (``P_MASS``, ...)
and size (``N_PARAM``) are generated as plain module-level ints: numba reads them as
compile-time constants. State vector ``X`` and auxiliary output ``AUX``:
:mod:`qball_common.truth_layout` (re-exported here).
"""
from qball_common.layouts import Field, Layout, reserved
from qball_common.sensor_frame import SENSOR_FIELDS

# the truth record (state X and AUX) is defined once, where every reader can use it
from qball_common.truth_layout import (  # noqa: F401  (re-exported)
    AUX, STATE, X_POS, X_VEL, X_QUAT, X_OMEGA, X_THRUST, X_PPOS, X_PVEL, X_STEP, N_STATE, N_DYN,
    A_WIND, A_TENSION, A_TAUT, A_CONTACT, A_PCONTACT, A_ACCEL, A_MEAN_WIND, A_NORMAL, N_AUX)

PARAMS = Layout("P", "P_", "N_PARAM", "Physics parameters", (
    Field("MASS", 1, "kg", "", "vehicle mass M"),
    Field("PMASS", 1, "kg", "", "payload mass m"),
    Field("ROPE", 1, "m", "", "rope length L"),
    Field("G", 1, "m/s^2", "", "gravity"),
    Field("ARM", 1, "m", "", "arm length l"),
    Field("IXX", 1, "kg m^2", "body FLU", "inertia about x"),
    Field("IYY", 1, "kg m^2", "body FLU", "inertia about y"),
    Field("IZZ", 1, "kg m^2", "body FLU", "inertia about z"),
    Field("MT", 1, "N", "", "thrust per rotor at u = 1"),
    Field("MY", 1, "N m", "", "yaw reaction torque per rotor at u = 1"),
    Field("WM", 1, "rad/s", "", "motor bandwidth"),
    Field("RHO", 1, "kg/m^3", "", "air density"),
    Field("CDA_H", 1, "m^2", "body x/y", "vehicle drag area, horizontal"),
    Field("CDA_V", 1, "m^2", "body z", "vehicle drag area, vertical"),
    Field("CDA_P", 1, "m^2", "", "payload drag area"),
    Field("MU", 1, "", "", "kinetic (sliding) Coulomb friction coefficient on the ground"),
    Field("FIXED", 1, "", "", "1.0: vehicle held fixed (test stand), payload free"),
    Field("PAYLOAD", 1, "", "", "1.0: payload attached"),
    Field("DT", 1, "s", "", "physics step"),
    Field("GROUND_K", 1, "N m/rad", "", "level-restoring stiffness of the ground on the vehicle"),
    Field("GROUND_C", 1, "N m s/rad", "", "rate damping of the ground on the vehicle"),
    Field("GROUND", 1, "", "", "1.0: ground plane z = 0 present"),
    Field("MOCAP_EVERY", 1, "", "", "motion capture samples every this many physics steps"),
    Field("MOCAP_POS_N", 1, "m", "", "mocap position noise (1 sigma)"),
    Field("MOCAP_ATT_N", 1, "rad", "", "mocap attitude noise (1 sigma, per axis)"),
    Field("PAY_POS_N", 1, "m", "", "payload marker position noise (1 sigma)"),
    Field("MU_STATIC", 1, "", "", "static Coulomb friction coefficient on the ground (>= P_MU)"),
))
PARAMS.export(globals())

NOISE = Layout("noise row", "NZ_", "N_NOISE",
               "Noise stream consumed by the physics step (one row of standard normals per "
               "physics step)", (
    Field("TURB", 5, "", "", "Dryden filter input"),
    Field("MOCAP", 3, "", "world ENU", "mocap vehicle position"),
    Field("MOCAP_ATT", 3, "", "body FLU", "mocap attitude (small rotation)"),
    Field("MOCAP_PAY", 3, "", "world ENU", "mocap payload marker position"),
))
NOISE.export(globals())

MOCAP_ROW = Layout("MB row", "MB_", "MB_WIDTH",
                   "Motion-capture ring buffer row (sampled inside the physics step, with noise)",
                   (
    Field("T", 1, "s", "", "sample time (-1: empty)"),
    Field("POS", 3, "m", "world ENU", "vehicle position"),
    Field("QUAT", 4, "", "body FLU -> world ENU", "vehicle attitude [w, x, y, z]"),
    Field("PPOS", 3, "m", "world ENU", "payload marker position"),
))
MOCAP_ROW.export(globals())
MB_ROWS = 128  # rows of the ring

GUST = Layout("gust row", "GUST_", "GUST_WIDTH", "One gust of the wind table", (
    Field("START", 1, "s", "", "start time"),
    Field("RISE", 1, "s", "", "1-cos rise time"),
    Field("HOLD", 1, "s", "", "hold time at the peak"),
    Field("PEAK", 1, "m/s", "", "peak speed"),
    Field("DIR", 1, "rad", "world ENU", "direction the gust blows TOWARD, from +x toward +y"),
))
GUST.export(globals())
MAX_GUSTS = 16

WIND = Layout("W", "W_", "N_WIND", "Wind parameters", (
    Field("SPEED", 1, "m/s", "", "mean wind speed"),
    Field("DIR", 1, "rad", "world ENU", "mean direction the wind blows TOWARD, from +x toward +y"),
    Field("SPD_VAR", 1, "", "", "relative speed variation amplitude (0.1 = +-10 %)"),
    Field("SPD_PERIOD", 1, "s", "", "speed variation period"),
    Field("DIR_VAR", 1, "rad", "", "direction variation amplitude"),
    Field("DIR_PERIOD", 1, "s", "", "direction variation period"),
    Field("ONSET", 1, "s", "", "time the mean wind starts"),
    Field("RAMP", 1, "s", "", "1-cos ramp length of the onset"),
    Field("TURB", 1, "", "", "1.0: turbulence on"),
    Field("N_GUSTS", 1, "", "", "number of gusts in the table that follows"),
    Field("GUST0", GUST.size * MAX_GUSTS, "", "",
          f"gust table: {MAX_GUSTS} rows of GUST_* (see the gust row)"),
))
WIND.export(globals())

TURB = Layout("TD", "T_", "N_TURB", "Turbulence data (see sitl.turbulence)", (
    Field("X", 5, "m/s", "", "Dryden filter state"),
    Field("PHI", 25, "", "", "transition matrix, 5x5 row-major"),
    Field("CHOL", 25, "", "", "Cholesky factor of the process noise, 5x5 row-major"),
    Field("C", 15, "", "", "output matrix (u, v, w from the state), 3x5 row-major"),
))
TURB.export(globals())

SENSORS = Layout("S", "S_", "N_SENS",
                 "Sensor frame (FLU / ENU, SI units; MAVLink conversion happens only in the "
                 "bridge): qball_common.sensor_frame", SENSOR_FIELDS)
SENSORS.export(globals())

SENSOR_PARAMS = Layout("sensor params", "SP_", "N_SPARAM", "Sensor parameters", (
    Field("ACC_N", 1, "m/s^2", "", "accelerometer white noise (1 sigma)"),
    Field("ACC_RW", 1, "m/s^2/sqrt(s)", "", "accelerometer bias random walk"),
    Field("GYR_N", 1, "rad/s", "", "gyro white noise (1 sigma)"),
    Field("GYR_RW", 1, "rad/s/sqrt(s)", "", "gyro bias random walk"),
    Field("MAG_N", 1, "gauss", "", "magnetometer white noise (1 sigma)"),
    Field("BARO_N", 1, "hPa", "", "barometer white noise (1 sigma)"),
    Field("MOC_LAT", 1, "s", "", "mocap latency"),
    Field("MAG_E", 3, "gauss", "world ENU", "world magnetic field east/north/up"),
    Field("P0", 1, "hPa", "", "sea-level pressure"),
    Field("ALT0", 1, "m", "AMSL", "ground altitude"),
    Field("TEMP", 1, "deg C", "", "temperature"),
    Field("G", 1, "m/s^2", "", "gravity"),
))
SENSOR_PARAMS.export(globals())

SENSOR_STATE = Layout("SS", "SS_", "N_SSTATE", "Sensor state", (
    Field("ACC_B", 3, "m/s^2", "body FLU", "accelerometer bias"),
    Field("GYR_B", 3, "rad/s", "body FLU", "gyro bias"),
    Field("T_LAST", 1, "s", "", "time of the last read"),
))
SENSOR_STATE.export(globals())

SENSOR_NOISE = Layout("sensor noise row", "SN_", "N_SNOISE",
                      "Standard normals consumed by one sensor read", (
    Field("ACC", 3, "", "body FLU", "accelerometer white noise"),
    Field("ACC_RW", 3, "", "body FLU", "accelerometer bias walk"),
    Field("GYR", 3, "", "body FLU", "gyro white noise"),
    Field("GYR_RW", 3, "", "body FLU", "gyro bias walk"),
    Field("MAG", 3, "", "body FLU", "magnetometer white noise"),
    Field("BARO", 1, "", "", "barometer white noise"),
    reserved(3, "drawn, not used (keeps the stream of earlier versions)"),
))
SENSOR_NOISE.export(globals())

FRAME_FLOATS = Layout("frame floats", "FF_", "N_FF",
                      "HIL frame encoder float table (sitl.hilframe)", (
    Field("X0", 3, "m", "ECEF", "geodetic origin"),
    Field("R", 9, "", "ENU -> ECEF", "rotation, row-major (LocalGeodetic._r)"),
    Field("A", 1, "m", "WGS-84", "semi-major axis"),
    Field("B", 1, "m", "WGS-84", "semi-minor axis"),
    Field("E2", 1, "m^2", "WGS-84", "a^2 - b^2"),
    Field("E", 1, "m", "WGS-84", "sqrt(a^2 - b^2)"),
    Field("A2", 1, "m^2", "WGS-84", "a ** 2 (as Python computes it)"),
    Field("B2", 1, "m^2", "WGS-84", "b ** 2"),
    Field("IAS", 1, "", "", "indicated / true airspeed"),
    Field("MG", 1, "mG/(m/s^2)", "", "mG per m/s^2 (1000 / g0)"),
    Field("COV", 21, "", "", "ATT_POS_MOCAP covariance"),
    Field("LAST_MOCAP_T", 1, "s", "", "state: time of the last mocap sample sent (-1: none)"),
))
FRAME_FLOATS.export(globals())

FRAME_INTS = Layout("frame ints", "FI_", "N_FI",
                    "HIL frame encoder integer table (sitl.hilframe)", (
    Field("SYSID", 1, "", "", "system id"),
    Field("COMPID", 1, "", "", "component id"),
    Field("STATE_EVERY", 1, "", "", "HIL_STATE_QUATERNION every this many frames"),
    Field("FIELDS", 1, "", "", "HIL_SENSOR.fields_updated"),
    Field("ID", 4, "", "", "message ids (frame order)"),
    Field("EXTRA", 4, "", "", "crc_extra (frame order)"),
    Field("NAME", 10, "", "", "DEBUG_VECT name, zero-padded bytes"),
    Field("SEQ", 1, "", "", "state: sequence number of the next message"),
    Field("COUNTDOWN", 1, "", "", "state: frames until the next HIL_STATE_QUATERNION (sent at 0)"),
))
FRAME_INTS.export(globals())

# --- kernel status codes -------------------------------------------------------------------------
STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_BAD_COMMAND = 2
STATUS_TEXT = ("ok", "the state became non-finite", "non-finite motor command")

__doc__ = (__doc__ or "") + "".join("\n" + t.summary() for t in (
    PARAMS, NOISE, MOCAP_ROW, GUST, WIND, TURB, SENSORS, SENSOR_PARAMS, SENSOR_STATE,
    SENSOR_NOISE, FRAME_FLOATS, FRAME_INTS))
