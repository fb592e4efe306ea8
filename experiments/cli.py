"""The exit convention of the experiments' command lines (bench, latest)."""

from __future__ import annotations

import sys
from typing import Callable


def run(main: Callable[[], object]) -> None:
    """Run `main()`; bad input (a SystemExit carrying a message) prints `error: ...` and exits 2."""
    try:
        main()
    except SystemExit as stop:
        if isinstance(stop.code, str):
            print(f"error: {stop.code}", file=sys.stderr)
            sys.exit(2)
        raise
