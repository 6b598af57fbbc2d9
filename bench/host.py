"""How busy the host was during a measurement: these machines are virtual and shared, and the
same bench can run 2-3x slower when the hypervisor takes CPU time away (steal). Linux /proc/stat."""

from __future__ import annotations


def _cpu_times() -> list[int]:
    with open("/proc/stat") as f:
        return [int(v) for v in f.readline().split()[1:]]  # user nice system idle iowait irq softirq steal ...


class HostLoad:
    """``with HostLoad() as h: ...`` then ``h.steal`` and ``h.busy``: the share of all CPU time,
    across all cores, that was stolen by the hypervisor and that was used (user + system + irq)."""

    steal = busy = float("nan")

    def __enter__(self) -> "HostLoad":
        try:
            self._t0 = _cpu_times()
        except OSError:
            self._t0 = None
        return self

    def __exit__(self, *exc) -> None:
        if self._t0 is None:
            return
        d = [b - a for a, b in zip(self._t0, _cpu_times())]
        total = sum(d[:8]) or 1
        self.steal = d[7] / total
        self.busy = (d[0] + d[1] + d[2] + d[5] + d[6]) / total

    def __str__(self) -> str:
        return f"host steal {100 * self.steal:.0f} %, busy {100 * self.busy:.0f} %"
