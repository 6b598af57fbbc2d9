"""MAVSDK (PyPI ``mavsdk`` 4.x: the C++ library through its C wrapper, synchronous plugins under
``mavsdk.plugins``) flies ``flipteam plant --autopilot px4`` (issue 25 §1): a client no one here wrote.

The plant sends to ``udpout:127.0.0.1:PORT``; MAVSDK listens there (``udpin://``), as it does for a PX4
SITL. Every wait polls MAVSDK's state (or retries a refused request) until a generous deadline: no
sleep-and-hope, no timing assertion.
"""

from __future__ import annotations

import time

import pytest
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import AccelerationNed, Offboard, OffboardError
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import FlightMode, Telemetry

from tests.support.harness import PlantProcess, free_port

DEADLINE = 30.0  # s: generous, the host is shared


def until(predicate, what: str, timeout: float = DEADLINE, every: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"not within {timeout:g} s: {what}")


class Client:
    """One MAVSDK instance listening on the plant's port, and its plugins."""

    def __init__(self, port: int) -> None:
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        self.system = self.mavsdk.first_autopilot(DEADLINE)
        assert self.system is not None, "MAVSDK found no autopilot"
        self.telemetry, self.action = Telemetry(self.system), Action(self.system)
        self.offboard, self.param = Offboard(self.system), Param(self.system)

    def mode_is(self, mode: FlightMode) -> bool:
        return self.telemetry.flight_mode() == mode

    def start_offboard(self) -> None:
        """offboard.start() until PX4 takes it: it refuses OFFBOARD (TEMPORARILY_REJECTED, MAVSDK's
        COMMAND_DENIED) until the setpoint stream has run for more than 1 s."""
        def started():
            try:
                self.offboard.start()
                return True
            except OffboardError as e:
                assert "COMMAND_DENIED" in str(e), e
                time.sleep(0.2)
                return False
        until(started, "offboard.start() accepted")

    def close(self) -> None:
        self.mavsdk.destroy()


@pytest.fixture
def px4(request):
    """A PX4 plant with the test's --param flags, and a MAVSDK client connected to it."""
    port = free_port()
    plant = PlantProcess(port, "--autopilot", "px4", *getattr(request, "param", ())).start()
    client = Client(port)
    try:
        yield plant, client, port
    finally:
        client.close()
        plant.stop()


@pytest.mark.parametrize("px4", [("--param", "COM_OF_LOSS_T=2.5", "--param", "COM_OBL_RC_ACT=4")], indirect=True)
def test_params_read_back_as_set_bytewise_int32_included(px4):
    _, client, _ = px4
    assert client.param.get_param_float("COM_OF_LOSS_T") == pytest.approx(2.5)
    assert client.param.get_param_int("COM_OBL_RC_ACT") == 4  # an INT32, bytewise: garbage if sent as a float
    assert client.param.get_param_int("COM_RC_OVERRIDE") == 1  # the default
    assert client.param.get_param_float("COM_RC_STICK_OV") == pytest.approx(30.0)


def test_arm_then_offboard_then_hold(px4):
    _, client, _ = px4
    until(lambda: client.mode_is(FlightMode.POSCTL), "boots in Position mode")
    assert not client.telemetry.armed()
    client.action.arm()
    until(client.telemetry.armed, "armed in HEARTBEAT")
    client.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, -0.5))  # up: PX4's take-off
    client.start_offboard()
    until(lambda: client.mode_is(FlightMode.OFFBOARD), "flight_mode OFFBOARD")
    client.offboard.stop()
    until(lambda: client.mode_is(FlightMode.HOLD), "flight_mode HOLD after offboard.stop()")
    assert client.telemetry.armed()


@pytest.mark.parametrize("px4", [("--param", "COM_OF_LOSS_T=1.5", "--param", "COM_OBL_RC_ACT=4")], indirect=True)
def test_setpoints_stopped_give_the_loss_action_after_the_timeout(px4):
    """The companion dies (its MAVSDK destroyed: its setpoints stop, nobody requests a mode); a second
    MAVSDK on the same port sees PX4 fly COM_OBL_RC_ACT's mode (4: Land)."""
    plant, client, port = px4
    client.action.arm()
    client.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, -0.5))
    client.start_offboard()
    until(lambda: client.mode_is(FlightMode.OFFBOARD), "flight_mode OFFBOARD")
    assert client.param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.5)
    client.close()
    watcher = Client(port)
    try:
        until(lambda: watcher.mode_is(FlightMode.LAND), "COM_OBL_RC_ACT's Land after COM_OF_LOSS_T")
    finally:
        watcher.close()
    plant.stop()
    assert plant.returncode == 0, plant.stderr
    assert plant.stats["mode"] == "LAND"
