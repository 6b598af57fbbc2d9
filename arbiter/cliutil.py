"""What every long-running ``flipteam`` subcommand's command line shares: errors as one line."""

from __future__ import annotations

import argparse


class ConfigError(Exception):
    """A bad flag or configuration; the command prints ``<prog>: error: <message>`` and exits 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` instead of printing usage and exiting."""

    def error(self, message: str):
        raise ConfigError(message)
