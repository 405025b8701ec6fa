"""Index layout of the flat arrays the compiled control laws work on.

Frames and units: world ENU (z up), body FLU, SI, Euler angles Z-Y-X (roll, pitch, yaw) as in
the paper's eq. (1); swing angles (alpha, beta) as in MODEL.md (n = (sb, sa cb, -ca cb)).

Estimate ``E`` (input)::

    E[0:3] position ENU m      E[3:6] velocity ENU m/s     E[6:9] roll, pitch, yaw rad
    E[9:12] body rates FLU rad/s
    E[12] alpha rad  E[13] beta rad  E[14] alpha' rad/s  E[15] beta' rad/s
    E[16] 1.0 when the rope is taut (payload hanging)
    E[17:20] acceleration ENU m/s^2 (the IMU specific force in the world frame, bias-corrected,
    gravity removed: the measurement the vertical disturbance observer compares with its
    command)

Reference ``R`` (input)::

    R[0:3] position ENU m  R[3:6] velocity m/s  R[6:9] acceleration m/s^2  R[9] yaw rad

Diagnostics ``D`` (output)::

    D[0:3] position error r_d - r, m          D[3:9] disturbance estimates x, y, z (m/s^2),
    roll, pitch, yaw (rad/s^2)                D[9:15] |W| of each RBF network
    D[15] 1.0 while any limit (motor, tilt, acceleration) is active
    D[16:19] roll, pitch, yaw setpoint rad    D[19] collective thrust N
    D[20:23] body torque command N m          D[23:25] swing feedback acceleration x, y m/s^2
"""

E_POS = 0
E_VEL = 3
E_EUL = 6
E_OMEGA = 9
E_ALPHA = 12
E_BETA = 13
E_ALPHA_D = 14
E_BETA_D = 15
E_TAUT = 16
E_ACC = 17
N_EST = 20

R_POS = 0
R_VEL = 3
R_ACC = 6
R_YAW = 9
N_REF = 10

D_ERR = 0
D_DHAT = 3
D_WNORM = 9
D_SAT = 15
D_EUL_D = 16
D_THRUST = 19
D_TAU = 20
D_SWING_ACC = 23
N_DIAG = 25

# controller state C
C_GAMMA = 0  # position error integrals (3)
C_DHAT = 3  # adp estimates (6: x, y, z, roll, pitch, yaw)
C_W = 9  # RBF weights, 6 networks x 9 nodes
N_NODES = 9
C_GAMMA_ATT = C_W + 6 * N_NODES  # 63: attitude integrals (3)
C_CF = C_GAMMA_ATT + 3  # 66: command filter: roll (value, rate), pitch (value, rate)
C_LP = C_CF + 4  # 70: swing washout low-pass states (alpha, beta)
C_THAT = C_LP + 2  # 72: internal motor model thrusts (4)
C_SAT = C_THAT + 4  # 76: limit flag of the previous step
C_INIT = C_SAT + 1  # 77: 0 until the first step initialised the filters
C_DOB = C_INIT + 1  # 78: z disturbance observer: expected a_z, estimate (2)
N_CSTATE = C_DOB + 2
