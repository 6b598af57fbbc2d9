"""The vehicle in lockstep over real UDP: the paper's descent, numbering, reset, stale setpoints.

Precision: MAVLink carries the state as float32 (LOCAL_POSITION_NED z, vz) and the setpoint as
float32 (afz). The vehicle integrates in float64, so the reference is the pure model fed the
very float32-rounded inputs the vehicle received; its float64 states rounded to float32 must then
equal the wire values *exactly* (bit for bit), which is the precision the wire carries.
"""

import contextlib
import math

import numpy as np

from plant_sim.dynamics import AltitudeDynamics, transition_matrices
from tests.support.telemetry import assert_units_and_signs
from tests.support.harness import GroundLink, PlantProcess, free_port, mavlink

K = np.array([-1.63558709, -2.43850759])  # the paper's human LQR gain, u = K x
TARGET = 10.0
L = 30


@contextlib.contextmanager
def lockstep_plant(*args):
    port = free_port()
    with GroundLink(port) as link, PlantProcess(port, "--clock", "lockstep", *args) as plant:
        assert link.wait_heartbeat(15) is not None, "no HEARTBEAT from the vehicle"
        yield plant, link


def f32(x):
    return float(np.float32(x))


def test_paper_descent_matches_the_pure_dynamics_bit_for_bit():
    with lockstep_plant() as (plant, link):
        s = link.reset(TARGET + 1.0, 1.0, hold=TARGET)  # x_1 = (1, 1) relative to the target
        assert s is not None and s.time_boot_ms == 0
        ref = AltitudeDynamics(0.1, (TARGET + 1.0, 1.0))
        states, inputs = [s], []
        for k in range(1, L + 1):
            assert s.time_boot_ms == (k - 1) * 100  # step k is at t = (k - 1) dt
            x = np.array([-s.z - TARGET, -s.vz])  # from the wire (float32), NED -> up
            afz = f32(-float(K @ x))  # what the wire carries
            ref.step(-afz)
            s = link.step(s.time_boot_ms, afz)
            assert s is not None, f"no telemetry for step {k + 1}"
            assert s.z == f32(-ref.x[0]) and s.vz == f32(-ref.x[1]), (k, s, ref.x)
            states.append(s)
            inputs.append(afz)
        assert s.time_boot_ms == L * 100  # x_{L+1} at t = L dt
        echoes = [m for m in link.received if m.get_type() == "POSITION_TARGET_LOCAL_NED"]
        assert [m.afz for m in echoes] == inputs
        assert [m.time_boot_ms for m in echoes] == [k * 100 for k in range(L)]
        assert all(m.type_mask == 3135 for m in echoes)
    assert plant.returncode == 0
    assert plant.stats["setpoints_accepted"] == L and plant.stats["steps"] == L

    # It is the paper's closed loop x_{k+1} = (E + B K) x_k (the float32 wire only perturbs it).
    E, B = transition_matrices(0.1)
    x = np.array([1.0, 1.0])
    for k in range(L):
        x = (E + B @ K[None, :]) @ x
    np.testing.assert_allclose([-s.z - TARGET, -s.vz], x, atol=1e-5)


def test_telemetry_units_and_signs_follow_the_spec():
    with lockstep_plant("--home-amsl", "400") as (plant, link):
        assert link.reset(12.5, -2.0) is not None
        alt = next(m for m in reversed(link.received) if m.get_type() == "ALTITUDE")
        gpi = next(m for m in reversed(link.received) if m.get_type() == "GLOBAL_POSITION_INT")
        lpn = next(m for m in reversed(link.received) if m.get_type() == "LOCAL_POSITION_NED")
        assert_units_and_signs(alt, gpi, lpn, altitude=12.5, velocity=-2.0, home_amsl=400.0)
        hb = link.wait_type("HEARTBEAT", 3)
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1


def test_stale_and_foreign_setpoints_do_not_advance_time():
    with lockstep_plant() as (plant, link):
        s = link.reset(11.0, 0.0)
        link.send_setpoint(100, 0.0)  # for a future step
        link.send_setpoint(0, 0.0, target_system=2)  # for another vehicle
        link.send_setpoint(0, 0.0, target_component=5)  # for another component
        assert link.wait_type("LOCAL_POSITION_NED", 0.5, time_boot_ms=100) is None
        s = link.step(0, 0.0)
        assert s is not None and s.time_boot_ms == 100
        link.send_setpoint(0, -1.0)  # for a past step: ignored
        assert link.wait_type("LOCAL_POSITION_NED", 0.5, time_boot_ms=200) is None
        link.send_setpoint(100, 0.0, target_component=0)  # component 0: any component
        s = link.wait_type("LOCAL_POSITION_NED", 2, time_boot_ms=200)
        assert s is not None and s.z == -11.0
    assert plant.stats["setpoints_stale"] == 2
    assert plant.stats["not_for_us"] == 2
    assert plant.stats["setpoints_accepted"] == 2


def test_reset_restarts_time_and_noise_and_refuses_absurd_states():
    args = ("--process-noise", "0.5", "--measurement-noise", "0.1,0.05", "--seed", "1")

    def episode(link, seed):
        s = link.reset(11.0, 1.0, seed=seed)
        out = [(s.z, s.vz)]
        for _ in range(5):
            s = link.step(s.time_boot_ms, 0.0)
            out.append((s.z, s.vz))
        return out

    with lockstep_plant(*args) as (plant, link):
        a = episode(link, 42)
        b = episode(link, 42)
        c = episode(link, 43)
        assert a == b and a != c  # same seed, same episode, bit for bit
        for bad in ((math.nan, 0.0), (11.0, math.inf), (1e9, 0.0)):
            assert link.reset(*bad) is None
        assert link.reset(11.0, 0.0, seed=1.5) is None  # a seed must be a whole number
        denied = [m for m in link.received if m.get_type() == "COMMAND_ACK"
                  and m.result == mavlink.MAV_RESULT_DENIED]
        assert len(denied) == 4 and all(m.target_system == 1 and m.target_component == 191 for m in denied)
        link.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = link.wait_type("COMMAND_ACK", 3, command=mavlink.MAV_CMD_NAV_TAKEOFF)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        # a denied reset leaves the vehicle where it was: time continues from the last episode
        s = link.step(500, 0.0)
        assert s is not None and s.time_boot_ms == 600
    st = plant.stats
    assert (st["resets_accepted"], st["resets_denied"], st["commands_unsupported"]) == (3, 4, 1)


def test_waiting_vehicle_repeats_its_current_step_with_the_heartbeat():
    with lockstep_plant() as (plant, link):
        s = link.reset(11.0, 0.0)
        again = link.wait_type("LOCAL_POSITION_NED", 3)
        assert again is not None and (again.time_boot_ms, again.z) == (0, s.z)
