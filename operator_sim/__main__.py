"""``python -m operator_sim ...`` is ``flipteam operator ...``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
