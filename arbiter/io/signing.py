"""MAVLink 2 signing key files.

A key file holds the 32-byte secret key either as exactly 32 raw bytes, or as 64 hexadecimal
characters (upper or lower case; surrounding whitespace such as a trailing newline is ignored).
A file of exactly 32 bytes is always read as raw bytes. The key is read from a file so that it
never appears on a command line (visible in ``ps``) and it is never logged.
"""

from __future__ import annotations

import os
import stat

KEY_LEN = 32


class KeyFileError(ValueError):
    """The key file cannot be read or does not hold a key; the message is one line."""


def load_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte MAVLink 2 signing key from ``path`` (raw 32 bytes or 64 hex characters)."""
    try:
        with open(path, "rb") as f:
            data = f.read(4096)
    except OSError as e:
        raise KeyFileError(f"cannot read signing key file {os.fspath(path)!r}: {e.strerror or e}") from None
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise KeyFileError(
        f"signing key file {os.fspath(path)!r}: expected 32 raw bytes or 64 hex characters, "
        f"got {len(data)} bytes")


def key_file_is_private(path: str | os.PathLike) -> bool:
    """False if group or others may read the key file (like ssh, worth a warning)."""
    try:
        return not (os.stat(path).st_mode & (stat.S_IRWXG | stat.S_IRWXO))
    except OSError:
        return True
