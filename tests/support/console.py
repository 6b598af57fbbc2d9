"""The live system with a person's console: plant_sim and the arbiter on the wall clock (10 Hz),
``flipteam console`` as the operator, and headless Chromium (Debian's, driven by Playwright)."""

from __future__ import annotations

import json
import re
import socket
import urllib.request
from pathlib import Path

from arbiter.core import protocol as P
from arbiter.tools.processes import Child, free_port

from .stack import Stack, forwards, wait_until

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


class ConsoleStack:
    """plant + arbiter (realtime, episodes for ever) + console on fresh loopback ports."""

    def __init__(self, tmp_path, *console_args, arbiter_args=("--policy", "theorem")):
        self.stack = Stack(tmp_path, *arbiter_args, clock="realtime", operator=False, await_operator=0)
        self.port = free_port(socket.SOCK_STREAM)
        self.console = Child("console", ["console", "--connect", self.stack.endpoint, "--port", str(self.port),
                                         *console_args])
        line = wait_until(lambda: next((ln for ln in self.console.lines if "open http://" in ln), None)
                          if self.console.proc.poll() is None else self._died(), 60, "the console's URL")
        self.url = re.search(r"http://\S+", line).group(0)
        self.origin = self.url.rstrip("/")
        self.keys = P.VehicleKeys("v1")
        wait_until(lambda: (self.stack.record / "events.jsonl").exists() and forwards(self.records()), 60,
                   "the arbiter forwarding setpoints")

    def _died(self):
        raise AssertionError(f"console exited {self.console.proc.returncode}: {self.console.tail(5)}")

    def status(self) -> dict:
        with urllib.request.urlopen(self.url + "status", timeout=10) as r:
            return json.loads(r.read())

    def records(self):
        return self.stack.records()

    def stop(self):
        self.console.stop()
        self.stack.stop()


def launch_chromium(playwright):
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} is missing: run .ci/install-browser"
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
