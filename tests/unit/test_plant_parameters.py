"""Unit tests of plant_sim/parameters.py: the parameter protocol as a pure store, PX4's bytewise
INT32 encoding, ArduPilot's cast to float, the documented defaults and ranges, and --param."""

import struct

import pytest

from arbiter.io.cli import ConfigError
from plant_sim.parameters import (ARDUPILOT_PARAMETERS, BYTEWISE, C_CAST, INT32, PX4_PARAMETERS, REAL32,
                                  ParameterStore, ParamValue)


def px4():
    return ParameterStore(PX4_PARAMETERS, BYTEWISE)


def ardupilot():
    return ParameterStore(ARDUPILOT_PARAMETERS + PX4_PARAMETERS[1:2], C_CAST)  # one INT32 to show the cast


def bits(i):
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_documented_defaults():
    s = px4()
    assert (s["COM_OF_LOSS_T"], s["COM_OBL_RC_ACT"], s["COM_RC_OVERRIDE"], s["COM_RC_STICK_OV"]) == (1.0, 0, 1, 30.0)
    assert ParameterStore(ARDUPILOT_PARAMETERS, C_CAST)["GUID_TIMEOUT"] == 3.0


def test_request_list_sends_every_parameter_in_index_order():
    out = px4().on_request_list()
    assert [p.param_id for p in out] == ["COM_OBL_RC_ACT", "COM_OF_LOSS_T", "COM_RC_OVERRIDE", "COM_RC_STICK_OV"]
    assert [p.param_index for p in out] == [0, 1, 2, 3] and {p.param_count for p in out} == {4}


def test_px4_sends_an_int32_bytewise_and_a_real32_as_is():
    s = px4()
    s.set("COM_RC_OVERRIDE", 3)
    [v] = s.on_request_read("COM_RC_OVERRIDE", -1)
    assert v.param_type == INT32 and struct.pack("<f", v.param_value) == struct.pack("<i", 3)
    [t] = s.on_request_read("COM_OF_LOSS_T", -1)
    assert (t.param_value, t.param_type) == (1.0, REAL32)


def test_ardupilot_casts_an_int32_to_float():
    [v] = ardupilot().on_request_read("COM_OBL_RC_ACT", -1)
    assert (v.param_value, v.param_type) == (0.0, INT32)


def test_request_read_by_index_and_unknown_ones():
    s = px4()
    assert s.on_request_read("ignored", 1)[0].param_id == "COM_OF_LOSS_T"
    assert s.on_request_read("COM_OF_LOSS_T\x00\x00", -1)[0].param_index == 1
    assert s.on_request_read("NOPE", -1) == [] and s.on_request_read("", 9) == []


def test_param_set_decodes_by_the_autopilots_rule_and_answers_the_value_held():
    s = px4()
    assert s.on_set("COM_RC_OVERRIDE", bits(3), INT32) == [ParamValue("COM_RC_OVERRIDE", bits(3), INT32, 4, 2)]
    assert s["COM_RC_OVERRIDE"] == 3
    a = ardupilot()
    a.on_set("COM_OBL_RC_ACT", 5.0, INT32)
    assert a["COM_OBL_RC_ACT"] == 5
    assert a.on_set("GUID_TIMEOUT", 1.5, REAL32)[0].param_value == 1.5


def test_param_set_outside_the_documented_range_keeps_the_value():
    s = px4()
    assert s.on_set("COM_OF_LOSS_T", 61.0, REAL32)[0].param_value == 1.0
    assert s.on_set("COM_RC_STICK_OV", 4.0, REAL32)[0].param_value == 30.0
    assert s.on_set("COM_OBL_RC_ACT", bits(8), INT32)[0].param_value == bits(0)
    assert s.on_set("UNKNOWN", 1.0, REAL32) == []
    g = ParameterStore(ARDUPILOT_PARAMETERS, C_CAST)
    assert g.on_set("GUID_TIMEOUT", 0.05, REAL32)[0].param_value == 3.0


def test_cli_assignments():
    s = px4()
    s.apply_cli(["COM_OF_LOSS_T=0.5", "com_rc_override=3"])
    assert (s["COM_OF_LOSS_T"], s["COM_RC_OVERRIDE"]) == (0.5, 3)


@pytest.mark.parametrize("text, message", [
    ("COM_OF_LOSS", "unknown parameter 'COM_OF_LOSS'"),
    ("NOPE=1", "unknown parameter 'NOPE'"),
    ("COM_OF_LOSS_T=soon", "not a number: 'soon'"),
    ("COM_OBL_RC_ACT=1.5", "COM_OBL_RC_ACT is an integer"),
    ("COM_RC_STICK_OV=90", r"COM_RC_STICK_OV must be in \[5, 80\]"),
    ("COM_OF_LOSS_T=nan", "must be finite"),
])
def test_cli_errors_are_one_line(text, message):
    with pytest.raises(ConfigError, match=message) as e:
        px4().apply_cli([text] if "=" in text else [text + "=1"] if text != "COM_OF_LOSS" else [text + "=1"])
    assert "\n" not in str(e.value)


def test_cli_without_equals_sign():
    with pytest.raises(ConfigError, match="expected NAME=VALUE"):
        px4().apply_cli(["COM_OF_LOSS_T"])
