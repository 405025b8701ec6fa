"""The simulator: a typed object around the compiled kernels.

>>> from sitl.simulation import Simulator
>>> sim = Simulator()                      # QBall2 + payload defaults, resting on the ground
>>> sim.step([0.6] * 4, n_steps=4)         # 4 physics steps (4 ms) with u = 0.6 on all rotors
>>> sim.truth().pos_enu_m                  # ground truth
>>> sim.sensors().accel_flu_m_s2           # a sensor frame (computed only when read)
>>> sim.trigger_gust(peak_m_s=3.0, direction_to_deg=90.0, rise_s=0.5, hold_s=1.0)

Frames and units: README "Conventions" (world ENU z up, body FLU, SI). Sim time is the only
clock: ``t_s = step_count * dt_s`` exactly.
"""
from __future__ import annotations

import logging
import math
from collections import namedtuple
from dataclasses import dataclass

import numpy as np

from . import layout as ly
from .dynamics import SCRATCH_ROWS, SCRATCH_WIND, advance_and_sense, rope_is_taut
from .params import ConfigError, GustParams, SimConfig, build_section, load_config
from .sensors import read_sensors, swing_angles, swing_rates
from .turbulence import dryden_discrete, mil_8785c_low_altitude
from qball_common import frames
from qball_common.wind import (DIRECTION_LIMIT_DEG, MEAN_SPEED_MAX_M_S, ONSET_MAX_S,
                               TURBULENCE_SCALE_MAX)

log = logging.getLogger(__name__)

NOISE_BLOCK = 8192
#: the sensor output of a step that reads no sensor (see :func:`sitl.dynamics.advance_and_sense`)
_NO_READ = np.empty(0)
MIN_ADVECTION_SPEED_M_S = 0.5
#: the dtype of the command array the compiled step takes as it is (numpy keeps one instance)
_F64 = np.dtype(np.float64)


#: The simulator's kernel arrays as one group, for compiled loops outside the simulator (e.g.
#: an in-process flight): numba types a namedtuple by its fields, so a group cannot be passed
#: where another is expected, and the kernel reads every array by name. ``X`` ... ``sens`` are
#: the simulator's own arrays (written in place); ``noise`` (physics, one row per step from
#: row 0) and ``snoise`` (sensors, one row per read) are the continuation of its random streams.
SimArrays = namedtuple("SimArrays", "X P W TD noise MB scratch aux S SS snoise sens")


class StreamBuffers:
    """Memory for the random streams of compiled runs (:meth:`Simulator.begin_compiled_run`),
    kept by a caller that flies one run after another (e.g. one per thread): each stream's
    array grows to the largest run asked for and is reused, so a run draws its numbers into
    memory that is already mapped. One run at a time per instance."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def take(self, name: str, rows: int, width: int) -> np.ndarray:
        """A C-contiguous (rows, width) float64 view of the buffer ``name``."""
        buf = self._arrays.get(name)
        if buf is None or buf.shape[1] != width or buf.shape[0] < rows:
            buf = self._arrays[name] = np.empty((rows, width))
        return buf[:rows]


class SimulationError(RuntimeError):
    """The simulation reached a non-finite state; the message says when and what."""


@dataclass(frozen=True)
class Truth:
    """Ground truth at ``t_s`` (world ENU, body FLU, SI)."""
    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    accel_enu_m_s2: np.ndarray
    quat_wxyz: np.ndarray  # body FLU -> world ENU
    euler_rpy_rad: np.ndarray  # Z-Y-X (roll, pitch, yaw), paper eq. (1)
    omega_flu_rad_s: np.ndarray
    thrust_n: np.ndarray  # rotors 1..4
    payload_pos_enu_m: np.ndarray
    payload_vel_enu_m_s: np.ndarray
    alpha_rad: float
    beta_rad: float
    alpha_rate_rad_s: float
    beta_rate_rad_s: float
    swing_rad: float  # total rope angle from the vertical, arccos(cos a cos b)
    rope_tension_n: float
    rope_taut: bool
    on_ground: bool
    payload_on_ground: bool
    wind_enu_m_s: np.ndarray
    mean_wind_enu_m_s: np.ndarray


@dataclass(frozen=True)
class SensorFrame:
    """One sensor read (see :mod:`sitl.sensors`)."""
    t_s: float
    accel_flu_m_s2: np.ndarray
    gyro_flu_rad_s: np.ndarray
    mag_flu_gauss: np.ndarray
    abs_pressure_hpa: float
    temperature_c: float
    pressure_alt_m: float
    mocap_t_s: float  # when the delivered mocap sample was taken (-1: none yet)
    mocap_pos_enu_m: np.ndarray
    mocap_quat_wxyz: np.ndarray
    payload_pos_enu_m: np.ndarray
    alpha_rad: float
    beta_rad: float

    @classmethod
    def from_array(cls, s: np.ndarray) -> "SensorFrame":
        return cls(
            t_s=float(s[ly.S_T]),
            accel_flu_m_s2=s[ly.S_ACC:ly.S_ACC + 3].copy(),
            gyro_flu_rad_s=s[ly.S_GYRO:ly.S_GYRO + 3].copy(),
            mag_flu_gauss=s[ly.S_MAG:ly.S_MAG + 3].copy(),
            abs_pressure_hpa=float(s[ly.S_PRESS]),
            temperature_c=float(s[ly.S_TEMP]),
            pressure_alt_m=float(s[ly.S_BARO_ALT]),
            mocap_t_s=float(s[ly.S_MOC_T]),
            mocap_pos_enu_m=s[ly.S_MOC_POS:ly.S_MOC_POS + 3].copy(),
            mocap_quat_wxyz=s[ly.S_MOC_QUAT:ly.S_MOC_QUAT + 4].copy(),
            payload_pos_enu_m=s[ly.S_PAY_POS:ly.S_PAY_POS + 3].copy(),
            alpha_rad=float(s[ly.S_ALPHA]),
            beta_rad=float(s[ly.S_BETA]),
        )


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (roll, pitch, yaw) of a quaternion [w, x, y, z]."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Z-Y-X Euler angles (ENU/FLU, rad) -> attitude quaternion ``[w, x, y, z]`` as an array
    (:func:`qball_common.frames.quat_from_euler`)."""
    return np.array(frames.quat_from_euler(roll, pitch, yaw))


def hover_command(cfg: SimConfig) -> float:
    """Normalised motor command that holds the vehicle and a hanging payload in hover:
    u = (M + m) g / (4 Mt)."""
    m = cfg.payload.mass_kg if cfg.payload.attached else 0.0
    return (cfg.vehicle.mass_kg + m) * cfg.environment.gravity_m_s2 / (4.0 * cfg.vehicle.max_thrust_n)


class Simulator:
    """QBall2 + rope payload in wind, stepped in sim time.

    ``X``, ``P``, ``W`` are the flat kernel arrays (layout in :mod:`sitl.layout`); tests and
    tools may read them, and set ``X`` through :meth:`set_state`. A compiled loop that runs the
    kernels itself (an in-process flight) takes the arrays and the continued noise streams from
    :meth:`begin_compiled_run` and hands back what it used with :meth:`end_compiled_run`.
    """

    def __init__(self, cfg: SimConfig | None = None):
        self.cfg = cfg if cfg is not None else SimConfig()
        self.dt_s = self.cfg.dt_s
        self._every = max(1, int(round(self.cfg.sim.physics_rate_hz / self.cfg.sensors.mocap_rate_hz)))
        if self.cfg.sensors.mocap_latency_s * self.cfg.sensors.mocap_rate_hz > ly.MB_ROWS - 4:
            raise ConfigError("sensors.mocap_latency_s is longer than the mocap buffer holds")
        self.P = self._pack_params()
        self.S = self._pack_sensor_params()
        self.reset()

    @classmethod
    def from_toml(cls, path) -> "Simulator":
        return cls(load_config(path))

    # --- set-up ------------------------------------------------------------------------------
    def _pack_params(self) -> np.ndarray:
        c = self.cfg
        P = np.zeros(ly.N_PARAM)
        P[ly.P_MASS] = c.vehicle.mass_kg
        P[ly.P_PMASS] = c.payload.mass_kg
        P[ly.P_ROPE] = c.payload.rope_length_m
        P[ly.P_G] = c.environment.gravity_m_s2
        P[ly.P_ARM] = c.vehicle.arm_length_m
        P[ly.P_IXX] = c.vehicle.inertia_xx_kg_m2
        P[ly.P_IYY] = c.vehicle.inertia_yy_kg_m2
        P[ly.P_IZZ] = c.vehicle.inertia_zz_kg_m2
        P[ly.P_MT] = c.vehicle.max_thrust_n
        P[ly.P_MY] = c.vehicle.max_yaw_torque_n_m
        P[ly.P_WM] = c.vehicle.motor_bandwidth_rad_s
        P[ly.P_RHO] = c.environment.air_density_kg_m3
        P[ly.P_CDA_H] = c.vehicle.drag_area_horizontal_m2
        P[ly.P_CDA_V] = c.vehicle.drag_area_vertical_m2
        P[ly.P_CDA_P] = c.payload.drag_area_m2
        P[ly.P_MU] = c.environment.ground_friction_kinetic
        P[ly.P_MU_STATIC] = c.environment.ground_friction_static
        P[ly.P_FIXED] = 1.0 if c.sim.vehicle_fixed else 0.0
        P[ly.P_PAYLOAD] = 1.0 if c.payload.attached else 0.0
        P[ly.P_DT] = c.dt_s
        P[ly.P_GROUND_K] = c.environment.ground_level_stiffness_n_m_rad
        P[ly.P_GROUND_C] = c.environment.ground_level_damping_n_m_s_rad
        P[ly.P_GROUND] = 1.0 if c.environment.ground else 0.0
        P[ly.P_MOCAP_EVERY] = float(self._every)
        P[ly.P_MOCAP_POS_N] = c.sensors.mocap_pos_noise_m
        P[ly.P_MOCAP_ATT_N] = c.sensors.mocap_att_noise_rad
        P[ly.P_PAY_POS_N] = c.sensors.payload_pos_noise_m
        return P

    def _pack_sensor_params(self) -> np.ndarray:
        s = self.cfg.sensors
        e = self.cfg.environment
        S = np.zeros(ly.N_SPARAM)
        S[ly.SP_ACC_N] = s.accel_noise_m_s2
        S[ly.SP_ACC_RW] = s.accel_bias_walk_m_s2_sqrt_s
        S[ly.SP_GYR_N] = s.gyro_noise_rad_s
        S[ly.SP_GYR_RW] = s.gyro_bias_walk_rad_s_sqrt_s
        S[ly.SP_MAG_N] = s.mag_noise_gauss
        S[ly.SP_BARO_N] = s.baro_noise_hpa
        S[ly.SP_MOC_LAT] = s.mocap_latency_s
        S[ly.SP_MAG_E:ly.SP_MAG_E + 3] = (e.mag_east_gauss, e.mag_north_gauss, e.mag_up_gauss)
        S[ly.SP_P0] = e.sea_level_pressure_hpa
        S[ly.SP_ALT0] = e.ground_altitude_amsl_m
        S[ly.SP_TEMP] = e.temperature_c
        S[ly.SP_G] = e.gravity_m_s2
        return S

    def reset(self) -> None:
        """Back to the configured initial state, wind and random streams (same seed)."""
        c = self.cfg
        seed = c.sim.seed
        ss = np.random.SeedSequence(seed)
        phys_seq, sens_seq, bias_seq = ss.spawn(3)
        self._rng_phys = np.random.Generator(np.random.PCG64(phys_seq))
        self._rng_sens = np.random.Generator(np.random.PCG64(sens_seq))
        rng_bias = np.random.Generator(np.random.PCG64(bias_seq))
        self._noise = self._rng_phys.standard_normal((NOISE_BLOCK, ly.N_NOISE))
        self._noise_idx = 0
        self._snoise = self._rng_sens.standard_normal((NOISE_BLOCK // 4, ly.N_SNOISE))
        self._snoise_idx = 0
        self.SS = np.zeros(ly.N_SSTATE)
        self.SS[ly.SS_ACC_B:ly.SS_ACC_B + 3] = c.sensors.accel_bias_m_s2 * rng_bias.standard_normal(3)
        self.SS[ly.SS_GYR_B:ly.SS_GYR_B + 3] = c.sensors.gyro_bias_rad_s * rng_bias.standard_normal(3)
        self.MB = np.full((ly.MB_ROWS, ly.MB_WIDTH), -1.0)
        self.aux = np.zeros(ly.N_AUX)
        self._scratch = np.zeros((SCRATCH_ROWS, ly.N_DYN))
        self.sensor_array = np.zeros(ly.N_SENS)
        self._compiled_run = None  # the streams handed out by begin_compiled_run

        X = np.zeros(ly.N_STATE)
        x0, y0, z0 = c.initial.position_enu_m
        X[ly.X_POS:ly.X_POS + 3] = (x0, y0, z0)
        X[ly.X_QUAT:ly.X_QUAT + 4] = euler_to_quat(0.0, 0.0, c.initial.yaw_rad)
        L = c.payload.rope_length_m
        if c.initial.payload == "hanging" or z0 >= L or not c.environment.ground:
            X[ly.X_PPOS:ly.X_PPOS + 3] = (x0, y0, z0 - L)
            if c.environment.ground and z0 - L < 0.0 and c.payload.attached:
                raise ConfigError(
                    f"initial.payload = 'hanging' needs initial.position_enu_m[2] >= "
                    f"payload.rope_length_m = {L}, got {z0}")
        else:
            X[ly.X_PPOS:ly.X_PPOS + 3] = (x0, y0, 0.0)
        if not c.payload.attached:
            X[ly.X_PPOS:ly.X_PPOS + 3] = X[ly.X_POS:ly.X_POS + 3]
        self.X = X

        self.W = np.zeros(ly.N_WIND)
        self.TD = np.zeros(ly.N_TURB)
        w = c.wind
        self._wind_speed = w.mean_speed_m_s
        self._turb_scale = w.turbulence_scale
        self.W[ly.W_SPEED] = w.mean_speed_m_s
        self.W[ly.W_DIR] = math.radians(w.direction_to_deg)
        self.W[ly.W_SPD_VAR] = w.speed_variation
        self.W[ly.W_SPD_PERIOD] = w.speed_period_s
        self.W[ly.W_DIR_VAR] = math.radians(w.direction_variation_deg)
        self.W[ly.W_DIR_PERIOD] = w.direction_period_s
        self.W[ly.W_ONSET] = w.onset_s
        self.W[ly.W_RAMP] = w.ramp_s
        self.W[ly.W_TURB] = 1.0 if w.turbulence else 0.0
        self._n_gusts = 0
        for g in w.gusts:
            self._add_gust(g)
        self._rebuild_turbulence(stationary_start=True)
        self._refresh_aux()

    def _rebuild_turbulence(self, stationary_start: bool = False) -> None:
        w = self.cfg.wind
        w20 = self._wind_speed * self._turb_scale
        scales = mil_8785c_low_altitude(w.turbulence_altitude_m, w20)
        disc = dryden_discrete(scales, max(self._wind_speed, MIN_ADVECTION_SPEED_M_S), self.dt_s)
        self.TD[ly.T_PHI:ly.T_PHI + 25] = disc.phi.ravel()
        self.TD[ly.T_CHOL:ly.T_CHOL + 25] = disc.chol_q.ravel()
        self.TD[ly.T_C:ly.T_C + 15] = disc.c.ravel()
        if stationary_start:
            self.TD[ly.T_X:ly.T_X + 5] = disc.p0_chol @ self._rng_phys.standard_normal(5)

    def _add_gust(self, g: GustParams) -> None:
        if self._n_gusts >= ly.MAX_GUSTS:
            # drop the oldest finished gust slot: keep the table bounded
            self.W[ly.W_GUST0:ly.W_GUST0 + ly.GUST_WIDTH * (ly.MAX_GUSTS - 1)] = \
                self.W[ly.W_GUST0 + ly.GUST_WIDTH:ly.W_GUST0 + ly.GUST_WIDTH * ly.MAX_GUSTS].copy()
            self._n_gusts = ly.MAX_GUSTS - 1
        base = ly.W_GUST0 + ly.GUST_WIDTH * self._n_gusts
        self.W[base:base + ly.GUST_WIDTH] = (g.start_s, g.rise_s, g.hold_s, g.peak_m_s,
                                             math.radians(g.direction_to_deg))
        self._n_gusts += 1
        self.W[ly.W_N_GUSTS] = self._n_gusts

    def _refresh_aux(self) -> None:
        """The sample-instant outputs (tension, acceleration, contacts) at the present state,
        motors off, in the wind ``aux`` holds: no physics step (the state derivative of
        :func:`sitl.dynamics.rhs`, through the step kernel, so that a first run compiles the
        physics once)."""
        row = self._scratch[SCRATCH_WIND]
        row[0:3] = self.aux[ly.A_WIND:ly.A_WIND + 3]
        row[3:6] = self.aux[ly.A_MEAN_WIND:ly.A_MEAN_WIND + 3]
        _, _, status = advance_and_sense(
            self.X, self.P, self.W, self.TD, self._noise, self._noise_idx, np.zeros(4), 0,
            self.aux, self.MB, self._scratch, self.S, self.SS, self._snoise, self._snoise_idx,
            _NO_READ)
        assert status == ly.STATUS_OK  # no step, finite zero commands

    # --- stepping ------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.X[ly.X_STEP] * self.dt_s

    @property
    def step_count(self) -> int:
        return int(self.X[ly.X_STEP])

    def step(self, u, n_steps: int = 1) -> None:
        """Hold the motor commands ``u`` (4 normalised PWM values, clipped to [0, 1] by the
        motors) for ``n_steps`` physics steps. Raises :class:`SimulationError` on a
        non-finite state or command (the state is left as it was before the bad step)."""
        if (type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (4,)
                or not u.flags.c_contiguous):
            u = np.ascontiguousarray(u, dtype=np.float64)
            if u.shape != (4,):
                raise ValueError(f"step: u must have 4 entries, got shape {u.shape}")
        while n_steps > 0:
            room = NOISE_BLOCK - self._noise_idx
            if room <= 0:
                self._noise = self._rng_phys.standard_normal((NOISE_BLOCK, ly.N_NOISE))
                self._noise_idx = 0
                room = NOISE_BLOCK
            n = n_steps if n_steps <= room else room
            self._noise_idx, _, status = advance_and_sense(
                self.X, self.P, self.W, self.TD, self._noise, self._noise_idx, u, n, self.aux,
                self.MB, self._scratch, self.S, self.SS, self._snoise, self._snoise_idx,
                _NO_READ)
            if status != ly.STATUS_OK:
                raise SimulationError(
                    f"t = {self.t_s:.4f} s: {ly.STATUS_TEXT[status]}; state "
                    f"{np.round(self.X[:ly.N_DYN], 6).tolist()}, motor command {u.tolist()}")
            n_steps -= n

    def step_and_read(self, u: np.ndarray, n_steps: int) -> np.ndarray:
        """Fast path of :meth:`step` followed by :meth:`read_sensor_array` in one kernel call
        (``u``: 4 commands; a float64 array of 4 is passed through without a copy). Returns the
        sensor array (a view, overwritten by the next read)."""
        if (type(u) is not np.ndarray or u.dtype is not _F64 or u.shape != (4,)
                or u.strides != (8,)):  # (a float64 array of 4 is contiguous iff so strided)
            # anything else (a list, float32, a strided view, a wrong shape) would make numba
            # compile a new specialisation of the kernel, or silently read 4 of a longer array
            u = np.ascontiguousarray(u, dtype=np.float64)
            if u.shape != (4,):
                raise ValueError(f"step_and_read: u must have 4 entries, got shape {u.shape}")
        if (self._noise_idx + n_steps > NOISE_BLOCK
                or self._snoise_idx >= self._snoise.shape[0]):
            self.step(u, n_steps)
            return self.read_sensor_array()
        self._noise_idx, self._snoise_idx, status = advance_and_sense(
            self.X, self.P, self.W, self.TD, self._noise, self._noise_idx, u, n_steps, self.aux,
            self.MB, self._scratch, self.S, self.SS, self._snoise, self._snoise_idx,
            self.sensor_array)
        if status != ly.STATUS_OK:
            raise SimulationError(
                f"t = {self.t_s:.4f} s: {ly.STATUS_TEXT[status]}; state "
                f"{np.round(self.X[:ly.N_DYN], 6).tolist()}, motor command {np.asarray(u).tolist()}")
        return self.sensor_array

    # --- compiled runs outside the simulator ---------------------------------------------------
    def begin_compiled_run(self, physics_steps: int, sensor_reads: int,
                           buffers: "StreamBuffers | None" = None) -> tuple[SimArrays, int]:
        """The kernel arrays for a compiled loop of at most ``physics_steps`` physics steps and
        ``sensor_reads`` sensor reads that runs the simulator's kernels itself (an in-process
        flight): the simulator's own arrays, and its random streams continued exactly as
        :meth:`step` and :meth:`read_sensor_array` would draw them (``noise`` from row 0: the
        rest of the current block, then whole blocks from the same generator; ``snoise`` from
        the returned row index). Returns (arrays, first sensor-noise row). After the loop,
        :meth:`end_compiled_run` hands back how much of the streams it used.

        The blocks are drawn straight into one array per stream (no concatenation), in
        ``buffers`` when given: memory kept from one run to the next (fresh memory costs page
        faults of about the time it takes to draw the numbers into it). The simulator holds
        no reference into ``buffers`` after :meth:`end_compiled_run`."""
        rest = NOISE_BLOCK - self._noise_idx
        n_new = -(-max(0, physics_steps - rest) // NOISE_BLOCK)
        if n_new == 0:
            noise = self._noise[self._noise_idx:]
        else:
            rows = rest + n_new * NOISE_BLOCK
            noise = (np.empty((rows, ly.N_NOISE)) if buffers is None
                     else buffers.take("noise", rows, ly.N_NOISE))
            noise[:rest] = self._noise[self._noise_idx:]
            for i in range(n_new):
                a = rest + i * NOISE_BLOCK
                self._rng_phys.standard_normal(out=noise[a:a + NOISE_BLOCK])
        sblk = self._snoise.shape[0]
        ns_new = -(-max(0, self._snoise_idx + sensor_reads - sblk) // sblk)
        if ns_new == 0:
            snoise = self._snoise
        else:
            rows = (1 + ns_new) * sblk
            snoise = (np.empty((rows, ly.N_SNOISE)) if buffers is None
                      else buffers.take("snoise", rows, ly.N_SNOISE))
            snoise[:sblk] = self._snoise
            for i in range(1, 1 + ns_new):
                self._rng_sens.standard_normal(out=snoise[i * sblk:(i + 1) * sblk])
        self._compiled_run = (rest, n_new, noise, ns_new, snoise)
        arrays = SimArrays(self.X, self.P, self.W, self.TD, noise, self.MB, self._scratch,
                           self.aux, self.S, self.SS, snoise, self.sensor_array)
        return arrays, self._snoise_idx

    def end_compiled_run(self, physics_steps_used: int, sensor_noise_idx: int) -> None:
        """Leave the random streams where :meth:`step` and :meth:`read_sensor_array` would
        have left them after the compiled run begun by :meth:`begin_compiled_run`, which used
        ``physics_steps_used`` physics noise rows and ended at sensor-noise row
        ``sensor_noise_idx`` (of its ``snoise``)."""
        rest, n_new, noise, ns_new, snoise = self._compiled_run
        self._compiled_run = None
        # the block the streams continue in is copied out of the run's arrays: they may be a
        # caller's buffers, and a view would keep all of them alive
        if physics_steps_used < rest or n_new == 0:
            self._noise_idx += physics_steps_used
        else:
            # new block i (1-based) holds rows [rest + (i - 1) NB, rest + i NB) of ``noise``;
            # a run that used every row leaves the last block at its end (the next step draws)
            blk_i = min((physics_steps_used - rest) // NOISE_BLOCK + 1, n_new)
            a = rest + (blk_i - 1) * NOISE_BLOCK
            self._noise = noise[a:a + NOISE_BLOCK].copy()
            self._noise_idx = physics_steps_used - a
        sblk = self._snoise.shape[0]
        k = min(sensor_noise_idx // sblk, ns_new)
        if k > 0:
            self._snoise = snoise[k * sblk:(k + 1) * sblk].copy()
        self._snoise_idx = sensor_noise_idx - sblk * k

    def read_sensor_array(self) -> np.ndarray:
        """Sample all sensors now into ``self.sensor_array`` (layout ``S_*``) and return it.
        Fast path for in-process runners; :meth:`sensors` wraps it in a dataclass."""
        if self._snoise_idx >= self._snoise.shape[0]:
            self._snoise = self._rng_sens.standard_normal(self._snoise.shape)
            self._snoise_idx = 0
        self._snoise_idx = read_sensors(self.X, self.P, self.S, self.SS, self.aux, self.MB,
                                        self._snoise, self._snoise_idx, self.sensor_array)
        return self.sensor_array

    def sensors(self) -> SensorFrame:
        return SensorFrame.from_array(self.read_sensor_array())

    def truth(self) -> Truth:
        X = self.X
        q = X[ly.X_QUAT:ly.X_QUAT + 4].copy()
        d = X[ly.X_PPOS:ly.X_PPOS + 3] - X[ly.X_POS:ly.X_POS + 3]
        dd = X[ly.X_PVEL:ly.X_PVEL + 3] - X[ly.X_VEL:ly.X_VEL + 3]
        alpha, beta = swing_angles(d[0], d[1], d[2])
        alpha_rate, beta_rate = swing_rates(d[0], d[1], d[2], dd[0], dd[1], dd[2])
        return Truth(
            t_s=self.t_s,
            pos_enu_m=X[ly.X_POS:ly.X_POS + 3].copy(),
            vel_enu_m_s=X[ly.X_VEL:ly.X_VEL + 3].copy(),
            accel_enu_m_s2=self.aux[ly.A_ACCEL:ly.A_ACCEL + 3].copy(),
            quat_wxyz=q,
            euler_rpy_rad=quat_to_euler(q),
            omega_flu_rad_s=X[ly.X_OMEGA:ly.X_OMEGA + 3].copy(),
            thrust_n=X[ly.X_THRUST:ly.X_THRUST + 4].copy(),
            payload_pos_enu_m=X[ly.X_PPOS:ly.X_PPOS + 3].copy(),
            payload_vel_enu_m_s=X[ly.X_PVEL:ly.X_PVEL + 3].copy(),
            alpha_rad=alpha,
            beta_rad=beta,
            alpha_rate_rad_s=alpha_rate,
            beta_rate_rad_s=beta_rate,
            swing_rad=math.acos(max(-1.0, min(1.0, math.cos(alpha) * math.cos(beta)))),
            rope_tension_n=float(self.aux[ly.A_TENSION]),
            rope_taut=bool(rope_is_taut(X, self.P)),
            on_ground=bool(self.cfg.environment.ground and X[ly.X_POS + 2] <= 1e-9),
            payload_on_ground=bool(self.cfg.environment.ground and X[ly.X_PPOS + 2] <= 1e-9),
            wind_enu_m_s=self.aux[ly.A_WIND:ly.A_WIND + 3].copy(),
            mean_wind_enu_m_s=self.aux[ly.A_MEAN_WIND:ly.A_MEAN_WIND + 3].copy(),
        )

    def set_state(self, *, pos_enu_m=None, vel_enu_m_s=None, quat_wxyz=None, euler_rpy_rad=None,
                  omega_flu_rad_s=None, thrust_n=None, payload_pos_enu_m=None,
                  payload_vel_enu_m_s=None) -> None:
        """Overwrite parts of the state (tests, tools, initial conditions)."""
        X = self.X
        st = ly.STATE
        for value, name in ((pos_enu_m, "POS"), (vel_enu_m_s, "VEL"), (quat_wxyz, "QUAT"),
                            (omega_flu_rad_s, "OMEGA"), (thrust_n, "THRUST"),
                            (payload_pos_enu_m, "PPOS"), (payload_vel_enu_m_s, "PVEL")):
            if value is not None:
                X[st.slice(name)] = value
        quat = st.slice("QUAT")
        if euler_rpy_rad is not None:
            X[quat] = euler_to_quat(*euler_rpy_rad)
        X[quat] /= np.linalg.norm(X[quat])
        if not self.cfg.payload.attached:
            X[ly.X_PPOS:ly.X_PVEL + 3] = X[ly.X_POS:ly.X_VEL + 3]
        self._refresh_aux()

    # --- wind commands -------------------------------------------------------------------------
    def set_wind(self, *, mean_speed_m_s: float | None = None, direction_to_deg: float | None = None,
                 turbulence_scale: float | None = None, onset_s: float | None = None) -> None:
        """Change the mean wind / turbulence now (validated; ValueError names the argument).
        The turbulence filter keeps its state across the change."""
        for name, v, lo, hi in (("mean_speed_m_s", mean_speed_m_s, 0.0, MEAN_SPEED_MAX_M_S),
                                ("direction_to_deg", direction_to_deg, -DIRECTION_LIMIT_DEG,
                                 DIRECTION_LIMIT_DEG),
                                ("turbulence_scale", turbulence_scale, 0.0, TURBULENCE_SCALE_MAX),
                                ("onset_s", onset_s, 0.0, ONSET_MAX_S)):
            if v is not None and not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"set_wind: {name} must be in [{lo}, {hi}], got {v!r}")
        if mean_speed_m_s is not None:
            self._wind_speed = float(mean_speed_m_s)
            self.W[ly.W_SPEED] = self._wind_speed
        if direction_to_deg is not None:
            self.W[ly.W_DIR] = math.radians(direction_to_deg)
        if turbulence_scale is not None:
            self._turb_scale = float(turbulence_scale)
        if onset_s is not None:
            self.W[ly.W_ONSET] = onset_s
        if mean_speed_m_s is not None or turbulence_scale is not None:
            self._rebuild_turbulence()

    def trigger_gust(self, *, peak_m_s: float, direction_to_deg: float, rise_s: float,
                     hold_s: float, start_s: float | None = None) -> float:
        """Schedule a 1-cos gust (now, or at sim time ``start_s``). Returns its start time."""
        start = self.t_s if start_s is None else start_s
        try:
            g = build_section(GustParams, {"start_s": float(start), "peak_m_s": float(peak_m_s),
                                    "direction_to_deg": float(direction_to_deg),
                                    "rise_s": float(rise_s), "hold_s": float(hold_s)}, "gust.")
        except (TypeError, ValueError) as exc:
            raise ValueError(str(exc)) from None
        self._add_gust(g)
        log.info("t=%.3f s: gust %.2f m/s from %.0f deg (compass) scheduled at %.3f s",
                 self.t_s, peak_m_s, (-90.0 - direction_to_deg) % 360.0, start)
        return start

    @property
    def wind_settings(self) -> dict:
        return {"mean_speed_m_s": self._wind_speed,
                "direction_to_deg": math.degrees(self.W[ly.W_DIR]),
                "turbulence_scale": self._turb_scale,
                "onset_s": float(self.W[ly.W_ONSET])}
