"""qball_common.geodesy: the origin, the reference conversions and the fast path, held to
pymap3d."""
from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from qball_common.geodesy import (DEFAULT_ORIGIN, WGS84_A_M, WGS84_E2, GeoOrigin, LocalGeodetic,
                                  enu_to_geodetic, geodetic_to_enu, horizontal_distance_m)

ORIGINS = (DEFAULT_ORIGIN, GeoOrigin(-35.363261, 149.165230, 584.0), GeoOrigin(0.0, 179.9999, 0.0),
           GeoOrigin(89.5, -10.0, 2000.0))


def test_the_default_origin_is_px4_sitl_home():
    assert DEFAULT_ORIGIN == GeoOrigin(47.397742, 8.545594, 488.0)
    assert DEFAULT_ORIGIN.as_tuple() == (47.397742, 8.545594, 488.0)


def test_the_simulator_takes_origins_of_its_altitude_range():
    assert GeoOrigin(0.0, 0.0, 30000.0).alt_m == 30000.0  # a mission file may name any home
    assert GeoOrigin(0.0, 0.0, 488.0).check_simulated() == GeoOrigin(0.0, 0.0, 488.0)
    with pytest.raises(ValueError, match=r"GeoOrigin.alt_m must be in \[-1000, 20000\]"):
        GeoOrigin(0.0, 0.0, 30000.0).check_simulated()


def test_wgs84_constants_are_pymap3d_ellipsoid():
    ell = pymap3d.Ellipsoid.from_name("wgs84")
    assert WGS84_A_M == ell.semimajor_axis
    e2 = 1.0 - (ell.semiminor_axis / ell.semimajor_axis) ** 2
    assert WGS84_E2 == pytest.approx(e2, rel=1e-11)


@pytest.mark.parametrize("field,value", [("lat_deg", 91.0), ("lon_deg", -180.5),
                                         ("alt_m", math.inf), ("lat_deg", math.nan),
                                         ("lon_deg", True)])
def test_an_origin_out_of_range_is_refused_naming_the_field(field, value):
    args = dict(lat_deg=0.0, lon_deg=0.0, alt_m=0.0)
    args[field] = value
    with pytest.raises(ValueError, match=f"GeoOrigin.{field}"):
        GeoOrigin(**args)


def test_enu_geodetic_round_trips_and_equals_pymap3d():
    rng = np.random.default_rng(3)
    for origin in ORIGINS:
        for p in rng.uniform([-500, -500, -20], [500, 500, 300], size=(50, 3)):
            ref = pymap3d.enu2geodetic(*p, *origin.as_tuple(), deg=True)
            got = enu_to_geodetic(p, origin)
            assert got == tuple(float(v) for v in ref)
            np.testing.assert_allclose(geodetic_to_enu(*got, origin), p, atol=1e-6)


def test_the_fast_path_matches_pymap3d():
    rng = np.random.default_rng(4)
    for origin in ORIGINS:
        fast = LocalGeodetic(origin)
        assert fast.origin == origin
        for p in rng.uniform([-500, -500, -20], [500, 500, 300], size=(100, 3)):
            ref = enu_to_geodetic(p, origin)
            got = fast.enu_to_geodetic(*p)
            assert got[0] == pytest.approx(ref[0], abs=1e-10)
            assert abs((got[1] - ref[1] + 180) % 360 - 180) < 1e-10
            assert got[2] == pytest.approx(ref[2], abs=1e-6)
    # built from numbers, the same bits as from the origin
    a = LocalGeodetic(*DEFAULT_ORIGIN.as_tuple())
    b = LocalGeodetic(DEFAULT_ORIGIN)
    assert a(12.5, -3.0, 4.0) == b(12.5, -3.0, 4.0)


def test_north_east_up_raise_latitude_longitude_altitude():
    o = DEFAULT_ORIGIN
    lat, lon, alt = LocalGeodetic(o).enu_to_geodetic(1.0, 2.0, 3.0)
    assert lat > o.lat_deg and lon > o.lon_deg and alt == pytest.approx(o.alt_m + 3.0, abs=1e-5)


def test_horizontal_distance_agrees_with_the_enu_distance():
    o = DEFAULT_ORIGIN
    for e, n in ((100.0, 0.0), (0.0, 100.0), (-60.0, 80.0), (1000.0, -2000.0)):
        lat, lon, _ = enu_to_geodetic((e, n, 0.0), o)
        d = horizontal_distance_m(o.lat_deg, o.lon_deg, lat, lon)
        assert d == pytest.approx(math.hypot(e, n), rel=1e-3)
    assert horizontal_distance_m(0.0, 179.9999, 0.0, -179.9999) == pytest.approx(22.3, rel=1e-2)
    assert horizontal_distance_m(0.0, 0.0, math.nan, 0.0) == math.inf
