"""The ground station counts in its messages with the right number of the noun."""
from qball_common.wording import counted


def test_counted_singular_and_plural():
    assert counted(1, "item") == "1 item"
    assert counted(0, "item") == "0 items"
    assert counted(2, "parameter") == "2 parameters"
    assert counted(1, "entry", "entries") == "1 entry"
    assert counted(5, "entry", "entries") == "5 entries"
