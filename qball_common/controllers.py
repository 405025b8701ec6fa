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

Next to them, a controller of the user's own is named ``module:Name`` or
``path/to/file.py:Name`` (its interface: ``autopilot.control.external``); its label is its
name as given.
"""
from __future__ import annotations

__all__ = ["BKS", "ADP", "RBF", "CONTROLLERS", "CONTROLLER_IDS", "CONTROLLER_LABELS",
           "DEFAULT_CONTROLLER", "check_controller", "check_controller_spec", "controller_label",
           "is_external"]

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


def is_external(spec: str) -> bool:
    """True when ``spec`` names a controller of the user's own (``module:Name``)."""
    return ":" in spec


def check_controller_spec(spec: str) -> str:
    """``spec`` if it is a built-in name or of the form ``module:Name`` /
    ``path/to/file.py:Name`` (whether it imports is checked where it is loaded); ValueError
    naming the forms otherwise."""
    if spec in CONTROLLER_IDS:
        return spec
    module, sep, attr = spec.rpartition(":")
    if sep and module.strip() and attr.isidentifier():
        return spec
    raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)} or module:Name "
                     f"(or path/to/file.py:Name), got {spec!r}")


def controller_label(spec: str) -> str:
    """The label of tables and figures: Bks / Adp / Rbf, or a user's ``module:Name`` as given."""
    return CONTROLLER_LABELS.get(spec, spec)
