"""The MAVLink parameter protocol as a pure store (issue 25 §1): PARAM_REQUEST_LIST, PARAM_REQUEST_READ
(by id and by index), PARAM_SET -> PARAM_VALUE, and ``--param NAME=VALUE``.

No socket, no clock: every input is a method call and returns the PARAM_VALUE records to send.

The two autopilots put a value in PARAM_VALUE's float field differently, and a client decodes it by
the autopilot's rule (MAVSDK reads a PX4 INT32 bytewise: a value sent as a plain float reads back as
garbage):

- PX4 encodes bytewise: an INT32 parameter's four bytes travel as the float's bits (it announces
  MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE in AUTOPILOT_VERSION);
- ArduPilot casts every value to a float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).

The store keeps only values the parameter's documentation allows (its range, and whole numbers for an
INT32): a PARAM_SET outside them is answered with the unchanged value, which is how the protocol says
"not taken" (an emulation choice: the autopilots store any value and leave the range to the ground
station). Defaults and ranges are the firmware's, with the source named on each.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import NamedTuple

from arbiter.io.cli import ConfigError

__all__ = ["ParamSpec", "ParamValue", "ParameterStore", "PX4_PARAMETERS", "ARDUPILOT_PARAMETERS",
           "BYTEWISE", "C_CAST", "INT32", "REAL32", "parse_assignment"]

INT32, REAL32 = 6, 9  # MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
BYTEWISE, C_CAST = "bytewise", "c_cast"


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: int  # INT32 or REAL32
    default: float
    minimum: float
    maximum: float


#: PX4 v1.14 (src/modules/commander/commander_params.c)
PX4_PARAMETERS = (
    # offboard loss timeout, s: default 1.0, 0..60 (older releases had other defaults)
    ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0),
    # offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm
    ParamSpec("COM_OBL_RC_ACT", INT32, 0, 0, 7),
    # stick override bitmask: bit 0 auto modes, bit 1 offboard; default 1 (offboard NOT overridden)
    ParamSpec("COM_RC_OVERRIDE", INT32, 1, 0, 3),
    # stick override threshold, %: default 30, 5..80 (ManualControl.cpp compares the sticks' rate of change)
    ParamSpec("COM_RC_STICK_OV", REAL32, 30.0, 5.0, 80.0),
)
#: ArduPilot Copter (ArduCopter/Parameters.cpp)
ARDUPILOT_PARAMETERS = (
    # guided mode timeout, s: default 3, 0.1..5; velocity/acceleration targets older than this stop the vehicle
    ParamSpec("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0),
)


class ParamValue(NamedTuple):
    """PARAM_VALUE (22), param_value already encoded for the wire."""
    param_id: str
    param_value: float
    param_type: int
    param_count: int
    param_index: int


def _int_as_float_bits(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _float_bits_as_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def parse_assignment(text: str) -> tuple[str, str]:
    """``NAME=VALUE`` -> (NAME, VALUE text); ConfigError (one line) if there is no '='."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise ConfigError(f"--param {text!r}: expected NAME=VALUE")
    return name.strip().upper(), value.strip()


class ParameterStore:
    """The parameters of one autopilot, by name, in PARAM_VALUE index order (sorted by name)."""

    def __init__(self, specs, encoding: str) -> None:
        if encoding not in (BYTEWISE, C_CAST):
            raise ValueError(f"encoding must be {BYTEWISE} or {C_CAST}, got {encoding!r}")
        self.encoding = encoding
        self.specs = {s.name: s for s in sorted(specs, key=lambda s: s.name)}
        self._order = list(self.specs)
        self._values = {s.name: s.default for s in self.specs.values()}

    def __getitem__(self, name: str):
        return self._values[name]

    def problem(self, name: str, value: float) -> str | None:
        """Why ``value`` may not be stored in ``name`` (a few words), or None."""
        spec = self.specs.get(name)
        if spec is None:
            return f"unknown parameter {name!r} (known: {', '.join(self._order)})"
        if not math.isfinite(value):
            return f"{name} must be finite, got {value!r}"
        if spec.type == INT32 and value != int(value):
            return f"{name} is an integer, got {value!r}"
        if not spec.minimum <= value <= spec.maximum:
            return f"{name} must be in [{spec.minimum:g}, {spec.maximum:g}], got {value:g}"
        return None

    def set(self, name: str, value: float):
        """Store a value (int for INT32); ValueError (one line) if it is not allowed."""
        why = self.problem(name, float(value))
        if why is not None:
            raise ValueError(why)
        self._values[name] = int(value) if self.specs[name].type == INT32 else float(value)
        return self._values[name]

    def apply_cli(self, assignments) -> None:
        """Every ``--param NAME=VALUE``, in order; ConfigError (one line) for an unknown name or bad value."""
        for text in assignments:
            name, value_text = parse_assignment(text)
            try:
                value = float(value_text)
            except ValueError:
                raise ConfigError(f"--param {name}: not a number: {value_text!r}") from None
            why = self.problem(name, value)
            if why is not None:
                raise ConfigError(f"--param {why}")
            self.set(name, value)

    # ------------------------------------------------------------------ the wire

    def encode(self, name: str) -> float:
        value, spec = self._values[name], self.specs[name]
        if spec.type == INT32 and self.encoding == BYTEWISE:
            return _int_as_float_bits(value)
        return float(value)

    def decode(self, name: str, wire_value: float) -> float:
        if self.specs[name].type == INT32 and self.encoding == BYTEWISE:
            return float(_float_bits_as_int(wire_value))
        return float(wire_value)

    def _value(self, name: str) -> ParamValue:
        return ParamValue(name, self.encode(name), self.specs[name].type, len(self._order), self._order.index(name))

    def on_request_list(self) -> list[ParamValue]:
        """PARAM_REQUEST_LIST: every parameter, in index order."""
        return [self._value(n) for n in self._order]

    def on_request_read(self, param_id: str, param_index: int) -> list[ParamValue]:
        """PARAM_REQUEST_READ: by index, or by id when the index is -1; nothing for an unknown one."""
        if param_index >= 0:
            return [self._value(self._order[param_index])] if param_index < len(self._order) else []
        name = param_id.rstrip("\x00")
        return [self._value(name)] if name in self.specs else []

    def on_set(self, param_id: str, wire_value: float, param_type: int) -> list[ParamValue]:
        """PARAM_SET: store the decoded value if allowed, and answer with the value now held (the
        unchanged one if refused); nothing for an unknown name."""
        name = param_id.rstrip("\x00")
        if name not in self.specs:
            return []
        value = self.decode(name, wire_value)
        if self.problem(name, value) is None:
            self.set(name, value)
        return [self._value(name)]
