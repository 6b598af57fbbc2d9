"""Unit tests of arbiter/io/autopilots.py: the PX4 and ArduPilot Copter mode encodings, and their
agreement with pymavlink's own decoding (mavutil.mode_string_v10, interpret_px4_mode,
mode_mapping_acm, px4_map): a tlog read by pymavlink or MAVProxy names every mode as we do."""

import pytest

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import mavlink, mavutil


def heartbeat(autopilot, custom, base=ap.CUSTOM_MODE_FLAG):
    return mavlink.MAVLink_heartbeat_message(ap.MAV_TYPE_QUADROTOR, ap.AUTOPILOT_IDS[autopilot], base, custom,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def test_heartbeat_ids_and_the_armed_bit():
    assert ap.AUTOPILOT_IDS[ap.PX4] == 12 and ap.AUTOPILOT_IDS[ap.ARDUPILOT] == 3
    assert ap.autopilot_of(12) == ap.PX4 and ap.autopilot_of(3) == ap.ARDUPILOT and ap.autopilot_of(0) == ap.GENERIC
    assert ap.MAV_TYPE_QUADROTOR == 2 and ap.ARMED_FLAG == 128
    assert ap.is_armed(128 | 1) and not ap.is_armed(1 | 64)


def test_px4_encoding_main_mode_bits_16_to_23_sub_mode_24_to_31():
    assert ap.PX4_MODES["OFFBOARD"] == 0x00060000
    assert ap.PX4_MODES["POSCTL"] == 0x00030000
    assert ap.PX4_MODES["LOITER"] == 0x03040000  # AUTO.LOITER, Hold
    assert ap.custom_mode(ap.PX4, "hold") == 0x03040000
    assert ap.px4_main_sub(0x06040000) == (4, 6)


def test_ardupilot_copter_numbers():
    expected = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17,
                "GUIDED_NOGPS": 20}
    assert {k: ap.ARDUPILOT_MODES[k] for k in expected} == expected


@pytest.mark.parametrize("autopilot", [ap.PX4, ap.ARDUPILOT])
def test_name_and_custom_mode_both_ways(autopilot):
    table = ap.PX4_MODES if autopilot == ap.PX4 else ap.ARDUPILOT_MODES
    for name, number in table.items():
        assert ap.custom_mode(autopilot, name) == number
        assert ap.mode_name(autopilot, number) == name
    assert ap.mode_name(autopilot, 0x7F000000 if autopilot == ap.PX4 else 99) is None


def test_px4_ignores_the_sub_mode_outside_auto():
    assert ap.mode_name(ap.PX4, ap.PX4_MODES["OFFBOARD"] | (5 << 24)) == "OFFBOARD"


def test_unknown_names_and_autopilots_are_one_line_errors():
    with pytest.raises(ValueError, match="unknown px4 mode 'GUIDED'"):
        ap.custom_mode(ap.PX4, "GUIDED")
    with pytest.raises(ValueError, match="autopilot must be px4 or ardupilot"):
        ap.custom_mode("generic", "HOLD")


@pytest.mark.parametrize("autopilot", [ap.PX4, ap.ARDUPILOT])
def test_pymavlink_names_every_mode_as_we_do(autopilot):
    table = ap.PX4_MODES if autopilot == ap.PX4 else ap.ARDUPILOT_MODES
    for name, number in table.items():
        assert mavutil.mode_string_v10(heartbeat(autopilot, number)) == name
        assert mavutil.mode_string_v10(heartbeat(autopilot, number, base=ap.CUSTOM_MODE_FLAG | ap.ARMED_FLAG)) == name
    if autopilot == ap.PX4:
        for name, number in table.items():
            assert mavutil.interpret_px4_mode(0, number) == name
            _, main, sub = mavutil.px4_map[name]
            assert ap.px4_main_sub(number) == (main, sub)
    else:
        for name, number in table.items():
            assert mavutil.mode_mapping_acm[number] == name


def test_the_modes_the_issue_names_decode_through_pymavlink():
    names = {mavutil.mode_string_v10(heartbeat(ap.PX4, ap.PX4_MODES[n])) for n in ("OFFBOARD", "POSCTL")}
    names |= {mavutil.mode_string_v10(heartbeat(ap.ARDUPILOT, ap.ARDUPILOT_MODES[n])) for n in ("GUIDED", "LOITER")}
    assert names == {"OFFBOARD", "POSCTL", "GUIDED", "LOITER"}


def test_do_set_mode_params_and_set_mode_fields():
    # PX4: main and sub mode as small integers (Commander.cpp casts param2/param3 to uint8)
    assert ap.set_mode_command(ap.PX4, "OFFBOARD") == (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert ap.set_mode_command(ap.PX4, "HOLD") == (1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0)
    assert ap.set_mode_command(ap.ARDUPILOT, "GUIDED") == (1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert ap.set_mode_message(ap.PX4, "OFFBOARD") == (1, 0x00060000)
    assert ap.set_mode_message(ap.ARDUPILOT, "GUIDED") == (1, 4)


def test_our_do_set_mode_matches_pymavlink_set_mode_px4():
    for name in ap.PX4_MODES:
        _, main, sub = mavutil.px4_map[name]
        assert ap.set_mode_command(ap.PX4, name)[1:3] == (float(main), float(sub))
