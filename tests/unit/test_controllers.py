"""qball_common.controllers: the names, labels and ids every package uses."""
from __future__ import annotations

import pytest

from qball_common.controllers import (CONTROLLER_IDS, CONTROLLER_LABELS, CONTROLLERS,
                                      DEFAULT_CONTROLLER, check_controller)


def test_names_labels_and_ids():
    assert CONTROLLERS == ("bks", "adp", "rbf")
    assert [CONTROLLER_IDS[c] for c in CONTROLLERS] == [0, 1, 2]
    assert [CONTROLLER_LABELS[c] for c in CONTROLLERS] == ["Bks", "Adp", "Rbf"]
    assert DEFAULT_CONTROLLER == "rbf"


def test_an_unknown_controller_is_refused_naming_the_choices():
    assert check_controller("adp") == "adp"
    with pytest.raises(ValueError, match="bks, adp, rbf"):
        check_controller("pid")
