"""QBall2 + rope payload simulator (physics, wind, sensors) and its MAVLink HIL bridge."""
from qball_common.jit_cache import configure as _configure_jit_cache

_configure_jit_cache()  # before any kernel module is imported
