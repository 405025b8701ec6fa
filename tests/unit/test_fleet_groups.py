"""How a shared fleet's vehicles are split into process groups (qball_flights.fleet_groups)."""
from __future__ import annotations

import pytest

from qball_flights import fleet_groups as fg


@pytest.mark.parametrize("count, groups, expected", [
    (1, 1, [(0, 1)]),
    (3, 2, [(0, 2), (2, 1)]),
    (32, 2, [(0, 16), (16, 16)]),
    (33, 4, [(0, 9), (9, 8), (17, 8), (25, 8)]),
    (5, 5, [(0, 1), (1, 1), (2, 1), (3, 1), (4, 1)]),
])
def test_split_covers_every_vehicle_once_in_order_larger_groups_first(count, groups, expected):
    out = fg.split(count, groups)
    assert out == expected
    covered = [k for first, n in out for k in range(first, first + n)]
    assert covered == list(range(count))


@pytest.mark.parametrize("count, cores, expected", [
    (1, 2, 1), (16, 2, 1), (17, 2, 2), (32, 2, 2), (64, 2, 2), (64, 8, 4), (3, 1, 1),
    (40, 16, 3),
])
def test_auto_is_one_group_per_16_vehicles_at_most_one_per_core(count, cores, expected):
    assert fg.VEHICLES_PER_GROUP == 16
    assert fg.auto_groups(count, cores) == expected


def test_auto_split_uses_this_machines_cores(monkeypatch):
    monkeypatch.setattr(fg.os, "cpu_count", lambda: 3)
    assert fg.split(48) == [(0, 16), (16, 16), (32, 16)]
    monkeypatch.setattr(fg.os, "cpu_count", lambda: None)  # unknown: one core
    assert fg.split(48) == [(0, 48)]


@pytest.mark.parametrize("count, groups, match", [
    (3, 4, "every group needs a vehicle"),
    (3, 0, "integer >= 1"),
    (3, -1, "integer >= 1"),
    (3, 1.5, "integer >= 1"),
    (3, True, "integer >= 1"),
    (3, "two", "integer >= 1"),
    (0, 1, "count"),
])
def test_split_rejects_impossible_groupings(count, groups, match):
    with pytest.raises(ValueError, match=match):
        fg.split(count, groups)


@pytest.mark.parametrize("text, expected", [("auto", "auto"), ("AUTO", "auto"), ("2", 2),
                                            (" 3", 3)])
def test_parse_groups_takes_auto_or_a_positive_integer(text, expected):
    assert fg.parse_groups(text) == expected


@pytest.mark.parametrize("text", ["0", "-2", "1.5", "", "many"])
def test_parse_groups_names_what_is_wrong(text):
    with pytest.raises(ValueError, match="'auto' or an integer >= 1"):
        fg.parse_groups(text)
