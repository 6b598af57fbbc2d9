"""What every long-running ``flipteam`` subcommand's command line shares: errors as one line."""

from __future__ import annotations

import argparse
import math


class ConfigError(Exception):
    """A bad flag or configuration; the command prints ``<prog>: error: <message>`` and exits 2."""


def finite(text: str) -> float:
    """argparse type: a finite float (NaN and infinities are refused, as every field is)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


class OneLineParser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` instead of printing usage and exiting."""

    def error(self, message: str):
        raise ConfigError(message)
