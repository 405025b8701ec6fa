"""The sensor frame: what the simulator's sensors deliver at each read and what the autopilot's
flight core takes in (FLU / ENU, SI units; MAVLink conversion happens only at the HIL link).

One field table, :data:`SENSOR_FIELDS`; the simulator lays it out as ``S`` (``S_*``,
:mod:`sitl.layout`) and the autopilot as its sensor input (``I_*``, :mod:`autopilot.layout`),
so an in-process flight hands the one array to the other unchanged and the HIL link carries
the same fields.
"""
from qball_common.layouts import Field

SENSOR_FIELDS = (
    Field("T", 1, "s", "", "sample time"),
    Field("ACC", 3, "m/s^2", "body FLU", "specific force"),
    Field("GYRO", 3, "rad/s", "body FLU", "body rates"),
    Field("MAG", 3, "gauss", "body FLU", "magnetic field"),
    Field("PRESS", 1, "hPa", "", "absolute pressure"),
    Field("TEMP", 1, "deg C", "", "temperature"),
    Field("BARO_ALT", 1, "m", "AMSL", "pressure altitude"),
    Field("MOC_T", 1, "s", "", "time the delivered mocap sample was taken (-1: none yet)"),
    Field("MOC_POS", 3, "m", "world ENU", "mocap vehicle position"),
    Field("MOC_QUAT", 4, "", "body FLU -> world ENU", "mocap vehicle attitude [w, x, y, z]"),
    Field("PAY_POS", 3, "m", "world ENU", "mocap payload marker position"),
    Field("ALPHA", 1, "rad", "rope swing", "payload swing alpha, from the mocap markers"),
    Field("BETA", 1, "rad", "rope swing", "payload swing beta"),
)
