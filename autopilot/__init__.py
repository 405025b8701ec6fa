"""QBall2 flight stack: estimator, Bks / Adp / RBF-IBKS control cascade, commander, links."""
from ._jit_cache import configure as _configure_jit_cache

_configure_jit_cache(__path__[0], "autopilot")
