"""qball_common.ports: the port map of instance i."""
from __future__ import annotations

import pytest

from qball_common.ports import PORT_MAP_HELP, ports_for_instance


def test_instance_ports_follow_the_map():
    p = ports_for_instance(0)
    assert (p.hil, p.sim, p.gcs_out, p.gcs_link, p.sysid) == (4560, 14560, 14550, 18570, 1)
    p = ports_for_instance(3)
    assert (p.hil, p.sim, p.gcs_out, p.gcs_link, p.sysid) == (4563, 14563, 14553, 18573, 4)
    for base in ("4560+i", "14560+i", "14550+i", "18570+i", "1+i"):
        assert base in PORT_MAP_HELP


@pytest.mark.parametrize("bad", [-1, 1.5, True, 50000])
def test_a_bad_instance_is_refused(bad):
    with pytest.raises(ValueError, match="instance"):
        ports_for_instance(bad)
