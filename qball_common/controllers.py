"""The controller variants of the paper: their names (what every command line and
configuration takes), their labels (what tables and figures print) and their ids (the
``CTL_VARIANT`` parameter the control kernel switches on).

=====  =====  ==  ==========================================================================
name   label  id  controller
=====  =====  ==  ==========================================================================
bks    Bks    0   plain backstepping: no integral action, no adaptation
adp    Adp    1   adaptive backstepping
rbf    Rbf    2   adaptive backstepping with the RBF network (the paper's controller)
=====  =====  ==  ==========================================================================
"""
from __future__ import annotations

__all__ = ["BKS", "ADP", "RBF", "CONTROLLERS", "CONTROLLER_IDS", "CONTROLLER_LABELS",
           "DEFAULT_CONTROLLER", "check_controller"]

BKS, ADP, RBF = "bks", "adp", "rbf"
#: the names, in id order (argparse ``choices=``)
CONTROLLERS: tuple[str, ...] = (BKS, ADP, RBF)
#: name -> CTL_VARIANT
CONTROLLER_IDS: dict[str, int] = {BKS: 0, ADP: 1, RBF: 2}
#: name -> label of tables and figures
CONTROLLER_LABELS: dict[str, str] = {BKS: "Bks", ADP: "Adp", RBF: "Rbf"}
#: what a flight uses unless told otherwise
DEFAULT_CONTROLLER = RBF


def check_controller(name: str) -> str:
    """``name`` if it is a controller; ValueError naming the choices otherwise."""
    if name not in CONTROLLER_IDS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    return name
