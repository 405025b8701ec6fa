"""QBall2 + rope payload simulator (physics, wind, sensors) and its MAVLink HIL bridge."""
from ._jit_cache import configure as _configure_jit_cache

_configure_jit_cache(__path__[0], "sitl")
