"""The telemetry triple's units and signs (docs/wire.md), asserted the same way on the frames a
pure packing produced (tests/unit) and on those a running plant sent (tests/system)."""

from __future__ import annotations


def assert_units_and_signs(alt, gpi, lpn, *, altitude: float, velocity: float, home_amsl: float) -> None:
    """ALTITUDE, GLOBAL_POSITION_INT and LOCAL_POSITION_NED of one sample at time 0."""
    assert alt.time_usec == 0 and gpi.time_boot_ms == 0 and lpn.time_boot_ms == 0
    assert (alt.altitude_local, alt.altitude_relative, alt.altitude_amsl) == (altitude, altitude, home_amsl + altitude)
    assert gpi.relative_alt == round(altitude * 1000) and gpi.alt == round((home_amsl + altitude) * 1000)  # mm, AMSL
    assert gpi.vz == round(-velocity * 100)  # cm/s, down positive
    assert gpi.hdg == 65535  # unknown
    assert (lpn.z, lpn.vz) == (-altitude, -velocity)  # NED
