"""QBall2 flight stack: estimator, Bks / Adp / RBF-IBKS control cascade, commander, links."""
from qball_common.jit_cache import configure as _configure_jit_cache

_configure_jit_cache()  # before any kernel module is imported
