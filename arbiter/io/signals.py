"""Process set-up shared by the long-running commands: stopping reliably on SIGINT/SIGTERM
with Zenoh threads about, and a garbage collector that leaves the start-up heap alone."""

from __future__ import annotations

import gc
import signal
import threading


class StopOnSignals:
    """SIGINT/SIGTERM set ``stop``, reliably. The signals are blocked in this thread before any
    Zenoh (or BLAS) thread exists, so those threads inherit the block, and a dedicated thread
    takes them with ``sigwait``; Python-level handlers that also set ``stop`` cover threads that
    existed earlier. (With Python handlers alone, a SIGTERM was occasionally never acted on while
    Zenoh's threads were running.) Everything is restored on exit."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, stop: threading.Event):
        self.stop = stop
        self.active = threading.current_thread() is threading.main_thread()

    def __enter__(self):
        if not self.active:
            return self
        self._handlers = {sig: signal.signal(sig, lambda *_: self.stop.set()) for sig in self.SIGNALS}
        self._mask = signal.pthread_sigmask(signal.SIG_BLOCK, self.SIGNALS)
        self._done = False
        self._waiter = threading.Thread(target=self._wait, name="stop-on-signals", daemon=True)
        self._waiter.start()
        return self

    def _wait(self):
        signal.sigwait(self.SIGNALS)
        if not self._done:
            self.stop.set()

    def __exit__(self, *exc):
        if not self.active:
            return False
        self._done = True
        if self._waiter.is_alive():
            try:
                signal.pthread_kill(self._waiter.ident, signal.SIGTERM)  # wakes its sigwait
            except OSError:  # it has just exited
                pass
            self._waiter.join(1.0)
        signal.pthread_sigmask(signal.SIG_SETMASK, self._mask)
        for sig, handler in self._handlers.items():
            signal.signal(sig, handler)
        return False


def freeze_heap() -> None:
    """Move everything allocated so far (numpy, scipy, zenoh, the solved policy ...) out of the
    garbage collector's reach: a control loop then pays for collecting its own short-lived
    objects only, not for traversing the whole start-up heap at every full collection."""
    gc.collect()
    gc.freeze()


class StopRequest:
    """A stop flag that also wakes a ``select`` loop: ``request()`` (safe from a signal handler
    or another thread) sets it and makes :meth:`fileno` readable; the loop selects on it and
    calls :meth:`drain` when it is."""

    def __init__(self):
        import socket

        self.requested = False
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._w.setblocking(False)

    def fileno(self) -> int:
        return self._r.fileno()

    def request(self) -> None:
        self.requested = True
        try:
            self._w.send(b"\0")
        except OSError:  # full (a wake-up is pending anyway) or closed
            pass

    def drain(self) -> None:
        try:
            self._r.recv(64)
        except OSError:
            pass

    def close(self) -> None:
        for s in (self._r, self._w):
            try:
                s.close()
            except OSError:
                pass
