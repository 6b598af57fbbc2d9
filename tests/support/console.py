"""The live system with a person's console: plant_sim and the arbiter on the wall clock (10 Hz),
``flipteam console`` as the operator, and headless Chromium (Debian's, driven by Playwright)."""

from __future__ import annotations

import json
import re
import socket
import urllib.request
from pathlib import Path

from arbiter.core import protocol as P
from arbiter.io.recording import read
from arbiter.tools.processes import Child, free_port, free_ports

from .stack import Stack, forwards, wait_until

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


class ConsoleStack:
    """plant + arbiter (realtime, episodes for ever) + console on fresh loopback ports."""

    def __init__(self, tmp_path, *console_args, arbiter_args=("--policy", "theorem"), fleet: int | None = None):
        """``fleet``: the arbiter serves v1..vN (--fleet N), one plant each, and so does the console."""
        self.fleet = fleet
        fleet_args = () if fleet is None else ("--fleet", str(fleet))
        self.stack = st = Stack(tmp_path, *arbiter_args, *fleet_args, clock="realtime", operator=False,
                                await_operator=0, udp=free_port() if fleet is None else free_ports(fleet))
        for i in range(1, fleet or 1):  # vehicle i + 1 on the arbiter's MAVLink port + i
            st.plant = Child(f"plant{i + 1}", ["plant", "--mavlink", f"udpout:127.0.0.1:{st.udp + i}",
                                               *st.plant_args])
            st.plants.append(st.plant)
        self.port = free_port(socket.SOCK_STREAM)
        self.console = Child("console", ["console", "--connect", self.stack.endpoint, "--port", str(self.port),
                                         *fleet_args, *console_args])
        line = wait_until(lambda: next((ln for ln in self.console.lines if "open http://" in ln), None)
                          if self.console.proc.poll() is None else self._died(), 60, "the console's URL")
        self.url = re.search(r"http://\S+", line).group(0)
        self.origin = self.url.rstrip("/")
        self.keys = P.VehicleKeys("v1")
        for v in self.vehicles:
            wait_until(lambda: (self._record(v) / "events.jsonl").exists() and forwards(self.records(v)), 60,
                       f"the arbiter forwarding setpoints to {v}")

    def _died(self):
        raise AssertionError(f"console exited {self.console.proc.returncode}: {self.console.tail(5)}")

    def status(self) -> dict:
        with urllib.request.urlopen(self.url + "status", timeout=10) as r:
            return json.loads(r.read())

    def lane(self, vehicle: str = "v1") -> dict:
        """The console's status of one vehicle: pilot, answering, answers, intents."""
        return self.status()["vehicles"][vehicle]

    @property
    def vehicles(self) -> list[str]:
        return [f"v{i}" for i in range(1, (self.fleet or 1) + 1)]

    def _record(self, vehicle: str) -> Path:
        return self.stack.record if self.fleet is None else self.stack.record / vehicle

    def records(self, vehicle: str = "v1"):
        return read(self._record(vehicle))[1]

    def stop(self):
        self.console.stop()
        self.stack.stop()


def launch_chromium(playwright):
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: run .ci/install-browser"
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
