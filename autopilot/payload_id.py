"""In-flight identification of the payload: rope length L and payload mass m.

Compiled; stepped once per control step between the estimator and the cascade
(:func:`autopilot.core.core_step`), in sim time. Its state lives in the estimator state ``ES``
(``ES_PID_*``, :mod:`autopilot.layout`); it writes the payload the cascade uses into the
estimate (``E_PAY_M``, ``E_PAY_L``, :mod:`autopilot.control.layout`) and the rope length the
estimator's swing model and slack detection use (``ES_PID_L``). docs/PAYLOAD_ID.md derives it.

* Rope length: the distance |p - r| between the payload marker and the vehicle marker
  (motion capture) while the rope is taut.
* Payload mass: the vertical force balance of vehicle and payload (MODEL.md 2.1). The vehicle
  feels thrust, weight and the rope's pull F (vertical component F_z down):
  M f_z = T b3_z - F_z, with f_z = g + a_z the vertical specific force the IMU measures
  (world frame, E_ACC + g). The hanging payload is held by the same F_z:
  m (g + a_pz) = F_z. With the payload's vertical acceleration that of the vehicle
  (a_pz = a_z, the swing's own vertical motion is second order in the angles):

      y = T b3_z - M f_z = m f_z = m x,

  a line through the origin in the unknown m, fitted by exponentially weighted least squares
  (forgetting time constant PAY_EST_TAU): m = sum(lambda^k x y) / sum(lambda^k x^2).
  T is the collective thrust the rotors give now: the internal motor model of the lag
  pre-compensation (C_THAT), b3_z = cos(roll) cos(pitch) from the estimate.

Both fits start from the parameters PAY_ROPE_LEN / PAY_MASS as a prior worth
``PRIOR_WEIGHT_S`` of data, which is forgotten like any sample. They are frozen (the estimate
holds) while the vehicle is disarmed, while the rope is not taut (payload on the ground or
slack), during the first ``SETTLE_S`` after the rope became taut (the payload's lift-off jerk),
after the identification window of PAY_EST_WIN that follows (each lift-off opens a new one, with
what was identified before as its prior) and, for the mass, while a motor, tilt or acceleration limit is active (the commanded thrust
was not applied). PAY_EST = 0: the cascade and the estimator use PAY_MASS / PAY_ROPE_LEN as
given (the fits still run, so switching PAY_EST on takes effect at once).

Why a window and not a fit that runs all flight: a vertical force the balance does not model
adds to the weight it measures, and the mass cannot be told from it. In wind the tilted rotor
discs meet the air at an angle and the body-axis drag gets a vertical component (MODEL.md 2.4):
a fit that goes on learning in strong wind drifts by ~10 % of a 0.3 kg payload. The window
right after lift-off, near hover, sees the payload's weight almost alone.
"""
from __future__ import annotations

import math

from numba import njit

from qball_common.jit_inner import inner_njit

from .control.layout import C_SAT, C_THAT, E_ACC, E_EUL, E_PAY_L, E_PAY_M, E_TAUT
from .control.params import GI
from .layout import (ES_PID_L, ES_PID_LSUM, ES_PID_M, ES_PID_MSUM, ES_PID_TAUT_T, I_MOC_POS, I_MOC_T,
                     I_PAY_POS)

G_PAY_EST = GI["PAY_EST"]
G_PAY_TAU = GI["PAY_EST_TAU"]
G_PAY_WIN = GI["PAY_EST_WIN"]
G_PM = GI["PAY_MASS"]
G_L = GI["PAY_ROPE_LEN"]
G_M = GI["VEH_MASS"]
G_G = GI["GRAVITY"]

#: the parameters' weight in the fits at the start, as seconds of data
PRIOR_WEIGHT_S = 0.02
#: the fits wait this long after the rope became taut (lift-off transient)
SETTLE_S = 1.0
#: bounds of the mass estimate, kg (the PAY_MASS parameter's range)
MASS_MAX_KG = 5.0


@inner_njit
def payload_id_step(ES, G, S, E, C, dt, armed):
    """Update the rope-length and mass fits and write the payload in use to ``E_PAY_M`` /
    ``E_PAY_L`` and ``ES_PID_M`` / ``ES_PID_L``. ``C`` is the cascade state of the previous
    step (its motor model holds the thrust the rotors give now)."""
    g = G[G_G]
    w0 = PRIOR_WEIGHT_S / dt
    if ES[ES_PID_LSUM + 1] <= 0.0:
        # start (or after a reset): the parameters as the prior
        ES[ES_PID_LSUM + 0] = w0 * G[G_L]
        ES[ES_PID_LSUM + 1] = w0
        ES[ES_PID_MSUM + 0] = w0 * g * g * G[G_PM]
        ES[ES_PID_MSUM + 1] = w0 * g * g
        # a fresh start opens a window like a lift-off: on the ground at the first one, in the
        # air (an autopilot restarted in flight, the payload hanging) SETTLE_S after it is armed
        # with the rope taut (the estimate and the motor model have settled by then)
        ES[ES_PID_TAUT_T] = 0.0
    taut = armed and E[E_TAUT] > 0.5
    if taut:
        ES[ES_PID_TAUT_T] += dt
    else:
        # payload on the ground, rope slack, or disarmed with the payload hanging: the next
        # armed taut rope opens a new window
        ES[ES_PID_TAUT_T] = 0.0
    t_taut = ES[ES_PID_TAUT_T]
    win = G[G_PAY_WIN]
    if taut and t_taut >= SETTLE_S and (win <= 0.0 or t_taut < SETTLE_S + win):
        if t_taut - dt < SETTLE_S:
            # a new lift-off: what was identified before is the prior of this window
            ES[ES_PID_LSUM + 0] *= w0 / ES[ES_PID_LSUM + 1]
            ES[ES_PID_LSUM + 1] = w0
            ES[ES_PID_MSUM + 0] *= w0 * g * g / ES[ES_PID_MSUM + 1]
            ES[ES_PID_MSUM + 1] = w0 * g * g
        lam = math.exp(-dt / G[G_PAY_TAU])
        if S[I_MOC_T] >= 0.0:
            dx = S[I_PAY_POS + 0] - S[I_MOC_POS + 0]
            dy = S[I_PAY_POS + 1] - S[I_MOC_POS + 1]
            dz = S[I_PAY_POS + 2] - S[I_MOC_POS + 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            ES[ES_PID_LSUM + 0] = lam * ES[ES_PID_LSUM + 0] + d
            ES[ES_PID_LSUM + 1] = lam * ES[ES_PID_LSUM + 1] + 1.0
        if C[C_SAT] < 0.5:
            thrust_n = C[C_THAT + 0] + C[C_THAT + 1] + C[C_THAT + 2] + C[C_THAT + 3]
            b3z = math.cos(E[E_EUL + 0]) * math.cos(E[E_EUL + 1])
            x = E[E_ACC + 2] + g
            y = thrust_n * b3z - G[G_M] * x
            if x > 0.1 * g:
                ES[ES_PID_MSUM + 0] = lam * ES[ES_PID_MSUM + 0] + x * y
                ES[ES_PID_MSUM + 1] = lam * ES[ES_PID_MSUM + 1] + x * x
    if G[G_PAY_EST] > 0.5:
        L = ES[ES_PID_LSUM + 0] / ES[ES_PID_LSUM + 1]
        m = ES[ES_PID_MSUM + 0] / ES[ES_PID_MSUM + 1]
        if m < 0.0:
            m = 0.0
        elif m > MASS_MAX_KG:
            m = MASS_MAX_KG
    else:
        L = G[G_L]
        m = G[G_PM]
    ES[ES_PID_L] = L
    ES[ES_PID_M] = m
    E[E_PAY_L] = L
    E[E_PAY_M] = m
