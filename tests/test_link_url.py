"""One set of link-URL rules for the service's links and the simulator's (adapters/mavlink_io.check_link_url)."""

from __future__ import annotations

import pytest

import sitl.mavlink_io as sim_io
from companion.adapters.mavlink_io import check_link_url, open_link


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("udpin:127.0.0.1:99999", "bad link 'udpin:127.0.0.1:99999': expected udpin:HOST:PORT"),
        ("udpout:127.0.0.1", "bad link 'udpout:127.0.0.1': expected udpout:HOST:PORT"),
        ("tcp::5760", "bad link 'tcp::5760': expected tcp:HOST:PORT"),
        ("tcpin:host.invalid:5760", "bad link 'tcpin:host.invalid:5760': cannot resolve 'host.invalid'"),
    ],
)
def test_a_bad_network_url_is_the_same_one_line_on_both_sides(url: str, why: str) -> None:
    with pytest.raises(ValueError) as service_side:
        open_link(url, source_system=1, source_component=197)
    with pytest.raises(sim_io.LinkError) as sim_side:
        sim_io.open_link(url)
    assert str(service_side.value).startswith(why) and str(sim_side.value) == str(service_side.value)
    assert "\n" not in str(service_side.value)


def test_a_missing_device_is_refused_only_where_it_must_exist(tmp_path) -> None:
    dev = str(tmp_path / "ttyUSB9")
    with pytest.raises(ValueError, match="nor an existing serial device"):
        check_link_url(dev)
    check_link_url(dev, device_must_exist=False)  # the service waits for its device (reopened every second)
    check_link_url(f"{dev},57600", device_must_exist=False)
    check_link_url("udpin:127.0.0.1:14550")  # a good one passes
