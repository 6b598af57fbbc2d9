"""``python -m arbiter SUBCOMMAND ...`` is ``flipteam SUBCOMMAND ...``; ``python -m arbiter --OPTION ...``
(options, no subcommand) runs the service, ``flipteam arbiter --OPTION ...``."""

import sys

from .cli import main

argv = sys.argv[1:]
if argv and argv[0].startswith("--") and argv[0] != "--help":
    argv = ["arbiter", *argv]
sys.exit(main(argv))
