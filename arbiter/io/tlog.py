""".tlog recording: every MAVLink frame sent and received, as MAVProxy/QGroundControl write it.

A record is an 8-byte big-endian unsigned integer, the wall-clock (unix) time in microseconds,
followed by exactly one raw MAVLink frame (header, payload, CRC and, if signed, the signature).
pymavlink's ``mavlogdump.py`` and ``mavutil.mavlink_connection("file.tlog")`` read it.

pymavlink's own ``setup_logfile()`` writes nothing on UDP links, so the vehicle and the arbiter
record frames themselves: outgoing frames by wrapping the connection's ``write`` (one call per
frame); incoming frames as they were received, cut from the datagram at their frame boundaries
(``mavlink.split_frames``), most of them never decoded (the arbiter decodes only what it reads;
frames pymavlink parsed are written from ``msg.get_msgbuf()``). Bytes that are not a frame (bad
CRC, garbage, truncated) are counted, not recorded: a reader could not resynchronise on them.
Each record is flushed so that a crash or kill loses at most the record being written; a receiver
may flush the frames of one datagram together (``flush=False``, then :meth:`TlogWriter.flush`).
"""

from __future__ import annotations

import struct
import time

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append-only .tlog writer, one flushed record per frame (or per datagram)."""

    def __init__(self, path: str, clock=time.time) -> None:
        self.path = path
        self._clock = clock
        self._f = open(path, "wb")
        self.records = 0

    def write(self, frame: bytes | bytearray, t_unix: float | None = None, flush: bool = True) -> None:
        t = self._clock() if t_unix is None else t_unix
        self._f.write(_STAMP.pack(int(t * 1e6)) + bytes(frame))
        if flush:
            self._f.flush()
        self.records += 1

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

