"""The arbiter's 1 Hz HEARTBEAT (MavlinkLink.heartbeat), packed by the frame codec since issue 27: on a
real loopback socket, the very bytes pymavlink's ``heartbeat_send`` packs for the same link (its
system, component, seq), MAV_TYPE_ONBOARD_CONTROLLER, MAVLink version 3."""

from __future__ import annotations

import socket

from arbiter.io.mavlink import mavlink
from arbiter.io.mavlink_link import COMPONENT_ID, MavlinkLink


class _Frames:
    def __init__(self):
        self.frames = []

    def write(self, buf):
        self.frames.append(bytes(buf))


def test_the_heartbeat_is_pymavlinks_frame_byte_for_byte():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(30.0)
    link = MavlinkLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", 7)
    theirs = mavlink.MAVLink(_Frames(), srcSystem=7, srcComponent=COMPONENT_ID)
    try:
        link.conn.mav.seq = theirs.seq = 254  # across the seq's wrap
        for _ in range(3):
            link.heartbeat()
            theirs.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                  mavlink.MAV_STATE_ACTIVE)
        got = [vehicle.recv(65536) for _ in range(3)]
        assert got == theirs.file.frames
        m = mavlink.MAVLink(None).decode(bytearray(got[0]))
        assert (m.type, m.autopilot, m.system_status, m.mavlink_version) == (
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, mavlink.MAV_STATE_ACTIVE, 3)
        assert link.frames_out == 3 and link.conn.mav.seq == theirs.seq == 1
    finally:
        link.close()
        vehicle.close()
