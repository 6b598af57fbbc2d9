"""The set-up the emulated autopilots' unit tests share (tests/unit/test_plant_px4.py,
test_plant_ardupilot.py): a setpoint, the records of one kind, and the ground station's commands
in the vehicle's own mode encoding (PX4's or ArduPilot's), from ``requester`` (system, component)."""

from arbiter.io import autopilots as ap
from arbiter.io.mavlink import SET_POSITION_TARGET_LOCAL_NED, TYPE_MASK_ACCELERATION, mavlink
from plant_sim.px4 import Px4


def sp(afz, mask=TYPE_MASK_ACCELERATION):
    """SET_POSITION_TARGET_LOCAL_NED's fields (to system 1, component 1), afz the acceleration (NED)."""
    return SET_POSITION_TARGET_LOCAL_NED.fields(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0, 0, 0,
                                                0.0, 0.0, afz, 0, 0)


def of(out, kind):
    return [o for o in out if isinstance(o, kind)]


def texts(out):
    return [t.text for t in of(out, ap.StatusText)]


def set_mode(v, now, name, *, requester):
    """MAV_CMD_DO_SET_MODE to ``name`` packed as the vehicle's autopilot packs it."""
    autopilot = ap.PX4 if isinstance(v, Px4) else ap.ARDUPILOT
    return v.on_command(now, mavlink.MAV_CMD_DO_SET_MODE, ap.set_mode_command(autopilot, name), requester)


def arm(v, now, action=1.0, force=0.0, *, requester):
    return v.on_command(now, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (action, force), requester)
