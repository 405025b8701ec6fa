"""The truth record of a flight: index layout of the state vector ``X`` and the auxiliary
output ``AUX`` (flat float64 arrays).

The simulator's kernels write these arrays (:mod:`sitl.layout` re-exports the names); the truth
log (:mod:`qball_common.truthlog`), flight logs (:mod:`qball_common.flightlog`), metrics and reports
read them, so every reader has the format without importing the simulator. Frames and units
follow the README "Conventions" section: world ENU (z up), body FLU, SI units, quaternions
scalar-first ``[w, x, y, z]`` rotating body to world.

State vector ``X`` (``N_STATE`` entries)::

    X[0:3]    vehicle position, world ENU, m
    X[3:6]    vehicle velocity, world ENU, m/s
    X[6:10]   attitude quaternion body FLU -> world ENU, [w, x, y, z]
    X[10:13]  body rates p, q, r in body FLU, rad/s
    X[13:17]  rotor thrusts T1..T4, N (first-order motor lag state)
    X[17:20]  payload position, world ENU, m
    X[20:23]  payload velocity, world ENU, m/s
    X[23]     physics step counter k (sim time t = k * dt); exact integer stored as float

Auxiliary output ``AUX`` (written by the kernel after every step, read by the Python side)::

    AUX[0:3]   wind velocity at the vehicle, world ENU, m/s (mean + turbulence + gusts)
    AUX[3]     rope tension at the end of the step, N (0 when slack)
    AUX[4]     1.0 when the rope is taut
    AUX[5]     1.0 when the vehicle touches the ground
    AUX[6]     1.0 when the payload touches the ground
    AUX[7:10]  vehicle acceleration, world ENU, m/s^2 (for the IMU: specific force = a + g e_z)
    AUX[10:13] mean wind (no turbulence, no gust), world ENU, m/s
    AUX[13]    ground normal force on the vehicle, N
"""

# --- state -------------------------------------------------------------------------------
X_POS = 0
X_VEL = 3
X_QUAT = 6
X_OMEGA = 10
X_THRUST = 13
X_PPOS = 17
X_PVEL = 20
X_STEP = 23
N_STATE = 24
N_DYN = 23  # entries integrated by RK4 (everything but the step counter)

# --- auxiliary outputs -------------------------------------------------------------------------
A_WIND = 0
A_TENSION = 3
A_TAUT = 4
A_CONTACT = 5
A_PCONTACT = 6
A_ACCEL = 7
A_MEAN_WIND = 10
A_NORMAL = 13
N_AUX = 14
