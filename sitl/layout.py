"""Index layout of the flat float64 arrays that the compiled physics kernels work on.

The kernels in :mod:`sitl.dynamics` take flat arrays so that numba can compile them with no
Python objects in the hot loop; everything around them is typed (see :mod:`sitl.params` and
:mod:`sitl.simulation`). Frames and units follow the README "Conventions" section: world ENU
(z up), body FLU, SI units, quaternions scalar-first ``[w, x, y, z]`` rotating body to world.

State vector ``X`` and auxiliary output ``AUX``: :mod:`qball_common.truth_layout`.

Parameter vector ``P`` (``N_PARAM`` entries): see the ``P_*`` names below.
"""


# the truth record (state X and AUX) is defined once, where every reader can use it
from qball_common.truth_layout import (  # noqa: F401  (re-exported)
    X_POS, X_VEL, X_QUAT, X_OMEGA, X_THRUST, X_PPOS, X_PVEL, X_STEP, N_STATE, N_DYN, A_WIND, A_TENSION, A_TAUT, A_CONTACT, A_PCONTACT, A_ACCEL, A_MEAN_WIND, A_NORMAL, N_AUX)

# --- parameters ----------------------------------------------------------------------------
P_MASS = 0  # vehicle mass M, kg
P_PMASS = 1  # payload mass m, kg
P_ROPE = 2  # rope length L, m
P_G = 3  # gravity, m/s^2
P_ARM = 4  # arm length l, m
P_IXX = 5  # inertia, kg m^2
P_IYY = 6
P_IZZ = 7
P_MT = 8  # thrust per rotor at u = 1, N
P_MY = 9  # yaw reaction torque per rotor at u = 1, N m
P_WM = 10  # motor bandwidth, rad/s
P_RHO = 11  # air density, kg/m^3
P_CDA_H = 12  # vehicle drag area, horizontal (body x/y), m^2
P_CDA_V = 13  # vehicle drag area, vertical (body z), m^2
P_CDA_P = 14  # payload drag area, m^2
P_MU = 15  # kinetic (sliding) Coulomb friction coefficient on the ground
P_FIXED = 16  # 1.0: vehicle held fixed (test stand), payload free
P_PAYLOAD = 17  # 1.0: payload attached
P_DT = 18  # physics step, s
P_GROUND_K = 19  # level-restoring stiffness of the ground on the vehicle, N m / rad
P_GROUND_C = 20  # rate damping of the ground on the vehicle, N m s / rad
P_GROUND = 21  # 1.0: ground plane z = 0 present
P_MOCAP_EVERY = 22  # motion capture samples every this many physics steps
P_MOCAP_POS_N = 23  # mocap position noise, m (1 sigma)
P_MOCAP_ATT_N = 24  # mocap attitude noise, rad (1 sigma, per axis)
P_PAY_POS_N = 25  # payload marker position noise, m
P_MU_STATIC = 26  # static Coulomb friction coefficient on the ground (>= P_MU)
N_PARAM = 27

# --- noise stream consumed by the physics step (one row per physics step) ------------------
NZ_TURB = 0  # 5 standard normals for the Dryden filter
NZ_MOCAP = 5  # 9 standard normals for a mocap sample: pos(3), attitude(3), payload pos(3)
N_NOISE = 14

# --- motion-capture ring buffer rows (sampled inside the physics step, with noise) -----------
MB_T = 0  # sample time, s (-1: empty)
MB_POS = 1  # vehicle position ENU, m
MB_QUAT = 4  # vehicle attitude [w, x, y, z]
MB_PPOS = 8  # payload marker position ENU, m
MB_WIDTH = 11
MB_ROWS = 128

# --- wind parameters -----------------------------------------------------------------------
W_SPEED = 0  # mean wind speed, m/s
W_DIR = 1  # mean direction the wind blows TOWARD, rad from +x toward +y
W_SPD_VAR = 2  # relative speed variation amplitude (0.1 = +-10 %)
W_SPD_PERIOD = 3  # s
W_DIR_VAR = 4  # direction variation amplitude, rad
W_DIR_PERIOD = 5  # s
W_ONSET = 6  # time the mean wind starts, s
W_RAMP = 7  # 1-cos ramp length of the onset, s
W_TURB = 8  # 1.0: turbulence on
W_N_GUSTS = 9  # number of gusts in the table that follows
W_GUST0 = 10  # gust rows start here
GUST_WIDTH = 5  # start_s, rise_s, hold_s, peak_m_s, direction_to_rad
MAX_GUSTS = 16
N_WIND = W_GUST0 + GUST_WIDTH * MAX_GUSTS

# --- turbulence data (see sitl.turbulence) ---------------------------------------------------
T_X = 0  # filter state (5)
T_PHI = 5  # 5x5 row-major
T_CHOL = 30  # 5x5 row-major
T_C = 55  # 3x5 row-major
N_TURB = 70

# --- sensor frame (FLU / ENU, SI units; MAVLink conversion happens only in the bridge) -------
S_T = 0  # sample time, s
S_ACC = 1  # specific force, body FLU, m/s^2
S_GYRO = 4  # body rates, body FLU, rad/s
S_MAG = 7  # magnetic field, body FLU, gauss
S_PRESS = 10  # absolute pressure, hPa
S_TEMP = 11  # temperature, deg C
S_BARO_ALT = 12  # pressure altitude AMSL, m
S_MOC_T = 13  # time the delivered mocap sample was taken, s (-1: none yet)
S_MOC_POS = 14  # mocap vehicle position ENU, m
S_MOC_QUAT = 17  # mocap vehicle attitude [w, x, y, z] body FLU -> world ENU
S_PAY_POS = 21  # mocap payload marker position ENU, m
S_ALPHA = 24  # payload swing alpha, rad (MODEL.md convention), from the mocap markers
S_BETA = 25  # payload swing beta, rad
N_SENS = 26

# --- sensor parameters / state ------------------------------------------------------------------
SP_ACC_N = 0
SP_ACC_RW = 1
SP_GYR_N = 2
SP_GYR_RW = 3
SP_MAG_N = 4
SP_BARO_N = 5
SP_MOC_LAT = 6
SP_MAG_E = 7  # world field east/north/up, gauss
SP_P0 = 10  # sea-level pressure, hPa
SP_ALT0 = 11  # ground altitude AMSL, m
SP_TEMP = 12  # deg C
SP_G = 13
N_SPARAM = 14
SS_ACC_B = 0  # accelerometer bias (3)
SS_GYR_B = 3  # gyro bias (3)
SS_T_LAST = 6  # time of the last read, s
N_SSTATE = 7
N_SNOISE = 19  # normals per sensor read

# --- kernel status codes -------------------------------------------------------------------------
STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_BAD_COMMAND = 2
STATUS_TEXT = ("ok", "the state became non-finite", "non-finite motor command")
